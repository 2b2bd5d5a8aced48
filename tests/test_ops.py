"""The custom ops against independent expectations (hand-computed values, finite
differences, brute-force roots), on whichever backend is active."""
import math

import numpy as np
import pytest
import torch

import torch_flatten
from torch_flatten import ops
from torch_flatten.mesh import TetMesh
from torch_flatten.step_bound import smallest_positive_root

from kernel_params import BACKENDS, use_backend

DTYPES = [torch.float64, torch.float32]
UNIT = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1.0]])


def random_mesh(k=50, seed=0, dtype=torch.float64):
    g = torch.Generator().manual_seed(seed)
    rest = torch.randn(k, 4, 3, generator=g, dtype=torch.float64)
    e = rest[:, 1:] - rest[:, :1]
    neg = torch.linalg.det(e) < 0
    rest[neg, 1], rest[neg, 2] = rest[neg, 2].clone(), rest[neg, 1].clone()
    verts = rest.reshape(-1, 3)
    tets = torch.arange(4 * k).reshape(k, 4)
    rinv = torch.linalg.inv((rest[:, 1:] - rest[:, :1]).transpose(1, 2))
    # A mild deformation that keeps every tet positive.
    x = verts + 0.05 * torch.randn(verts.shape, generator=g, dtype=torch.float64)
    bad = torch.linalg.det((x.reshape(k, 4, 3)[:, 1:] - x.reshape(k, 4, 3)[:, :1])) <= 0
    x.reshape(k, 4, 3)[bad] = rest[bad]           # keep the start injective
    return x.to(dtype), tets, rinv.to(dtype), verts.to(dtype)


def test_backend_reports():
    assert torch_flatten.backend() in ("cpp", "torch")
    assert torch_flatten.backend("cpu") == torch_flatten.backend()


@pytest.mark.parametrize("dtype", DTYPES)
def test_identity_is_six_and_rotation_invariant(dtype):
    x, tets, rinv, rest = random_mesh(dtype=dtype)
    d = ops.sd_density(rest, tets, rinv)
    tol = 1e-10 if dtype == torch.float64 else 1e-3
    assert torch.allclose(d, torch.full_like(d, 6.0), atol=tol)
    q, _ = torch.linalg.qr(torch.randn(3, 3, dtype=torch.float64))
    q = q * torch.sign(torch.linalg.det(q))
    rot = (x.double() @ q.T + torch.tensor([1.0, -2.0, 3.0], dtype=torch.float64)).to(dtype)
    assert torch.allclose(ops.sd_density(rot, tets, rinv), ops.sd_density(x, tets, rinv),
                          rtol=1e-9 if dtype == torch.float64 else 1e-4)


def test_hand_computed_single_tet():
    m = TetMesh(UNIT, np.array([[0, 1, 2, 3]]))
    tets, rinv = torch.tensor(m.tets), m.rest_inverse()
    stretch = torch.tensor(UNIT * np.array([2.0, 1.0, 1.0]))
    # sigma = (2, 1, 1): 4 + 1 + 1 + 1/4 + 1 + 1
    assert ops.sd_density(stretch, tets, rinv).item() == pytest.approx(8.25, rel=1e-14)
    a = 0.7
    shear = torch.tensor(UNIT @ np.array([[1, 0, 0], [a, 1, 0], [0, 0, 1.0]]))
    # J = [[1, a, 0], [0, 1, 0], [0, 0, 1]], J^-1 = [[1, -a, 0], ...]: 2 (3 + a^2)
    assert ops.sd_density(shear, tets, rinv).item() == pytest.approx(6 + 2 * a * a, rel=1e-14)
    # Gradient of the stretch case by hand: dD/dJ = 2J - 2 J^-T J^-1 J^-T = diag(4 - 1/4, 0, 0)
    x = stretch.clone().requires_grad_()
    ops.sd_density(x, tets, rinv).sum().backward()
    expect = np.zeros((4, 3))
    expect[1, 0], expect[0, 0] = 3.75, -3.75
    assert np.allclose(x.grad.numpy(), expect, atol=1e-13)


def test_inverted_tet_is_infinite():
    m = TetMesh(UNIT, np.array([[0, 1, 2, 3]]))
    flipped = torch.tensor(UNIT * np.array([1.0, 1.0, -1.0]))
    assert math.isinf(ops.sd_density(flipped, torch.tensor(m.tets), m.rest_inverse()).item())


@pytest.mark.parametrize("backend", BACKENDS)
def test_gradcheck_sd_density(backend, monkeypatch):
    dev = use_backend(backend, monkeypatch)
    x, tets, rinv, _ = (t.to(dev) for t in random_mesh(k=12))
    torch.autograd.gradcheck(lambda v: ops.sd_density(v, tets, rinv),
                             (x.clone().requires_grad_(),))


def test_gradcheck_template_density():
    g = torch.Generator().manual_seed(1)
    x = torch.randn(20, 3, generator=g, dtype=torch.float64, requires_grad=True)
    target = torch.randn(20, generator=g, dtype=torch.float64, requires_grad=True)
    weight = torch.rand(20, generator=g, dtype=torch.float64)
    torch.autograd.gradcheck(lambda v, t: ops.template_density(v, t, weight), (x, target))
    expect = weight * (x[:, 2] - target) ** 2
    assert torch.allclose(ops.template_density(x, target, weight), expect)


# ---- energies against their definition by singular values -----------------------------
def _rotation(g, det=1.0):
    q, _ = torch.linalg.qr(torch.randn(3, 3, generator=g, dtype=torch.float64))
    if float(torch.linalg.det(q)) * det < 0:
        q[:, 0] = -q[:, 0]
    return q


def known_deformation(sigmas, seed=0, reflected_frames=False):
    """Disjoint tets, tet k mapped by ``F_k = U_k diag(sigmas[k]) V_k^T`` plus a
    translation.  With ``reflected_frames`` U_k and V_k are both reflections (det F is
    still > 0), the case where an SVD must move the signs into a singular value.

    Returns ``(x, tets, rinv)``; the density of tet k is ``sum_i s_i^2 + s_i^-2``.
    """
    g = torch.Generator().manual_seed(seed)
    sig = torch.as_tensor(sigmas, dtype=torch.float64)
    k = sig.shape[0]
    x0, tets, rinv, rest = random_mesh(k=k, seed=seed)
    rest = rest.reshape(k, 4, 3)
    d = -1.0 if reflected_frames else 1.0
    f = torch.stack([_rotation(g, d) @ torch.diag(s) @ _rotation(g, d).T for s in sig])
    x = rest @ f.transpose(1, 2) + torch.randn(k, 1, 3, generator=g, dtype=torch.float64)
    return x.reshape(-1, 3), tets, rinv


def sd_energy_by_hand(x, tets, rinv, w):
    """``sum_k w_k (||F_k||^2 + ||F_k^-1||^2)`` written out with plain torch ops."""
    e = (x[tets[:, 1:]] - x[tets[:, :1]]).transpose(1, 2)
    f = e @ rinv
    return (w * ((f ** 2).sum((1, 2)) + (torch.linalg.inv(f) ** 2).sum((1, 2)))).sum()


@pytest.mark.parametrize("backend", BACKENDS)
def test_sd_energies_match_singular_value_definition(backend, monkeypatch):
    dev = use_backend(backend, monkeypatch)
    g = torch.Generator().manual_seed(2)
    sig = 0.4 + 1.8 * torch.rand(30, 3, generator=g, dtype=torch.float64)
    x, tets, rinv = (t.to(dev) for t in known_deformation(sig))
    w = torch.rand(30, generator=g, dtype=torch.float64)
    expect = float((w * (sig ** 2 + sig ** -2).sum(1)).sum())
    w = w.to(dev)
    assert float(ops.sd_energy(x, tets, rinv, w)) == pytest.approx(expect, rel=1e-12)
    assert float(ops.sd_energy_fused(x, tets, rinv, w)) == pytest.approx(expect, rel=1e-12)
    assert float(ops.sd_energy_and_grad(x, tets, rinv, w)[0]) == pytest.approx(expect, rel=1e-12)
    # An inverted tet of weight 0 adds exactly nothing to the fused energy; one of
    # nonzero weight makes it infinite.
    xi = x.clone()
    xi[tets[0, 3]] = 2 * xi[tets[0, 0]] - xi[tets[0, 3]]           # apex through the base
    w0 = w.clone()
    w0[0] = 0
    exp0 = expect - float(w[0]) * float((sig[0] ** 2 + sig[0] ** -2).sum())
    assert float(ops.sd_energy_fused(xi, tets, rinv, w0)) == pytest.approx(exp0, rel=1e-12)
    assert math.isinf(float(ops.sd_energy_fused(xi, tets, rinv, w)))


@pytest.mark.parametrize("backend", BACKENDS)
def test_fused_energy_ops_opcheck_and_gradcheck(backend, monkeypatch):
    dev = use_backend(backend, monkeypatch)
    x, tets, rinv, _ = random_mesh(k=10, seed=6)
    x, tets, rinv = x.to(dev), tets.to(dev), rinv.to(dev)
    w = torch.rand(10, dtype=torch.float64, device=dev)
    torch.library.opcheck(ops.sd_energy_fused, (x.clone().requires_grad_(), tets, rinv,
                                                w.clone().requires_grad_()))
    torch.library.opcheck(ops.sd_energy_and_grad, (x, tets, rinv, w))
    torch.autograd.gradcheck(lambda v, ww: ops.sd_energy_fused(v, tets, rinv, ww),
                             (x.clone().requires_grad_(), w.clone().requires_grad_()))
    # The one-pass gradient is the gradient of the energy written out by hand.
    e, g = ops.sd_energy_and_grad(x, tets, rinv, w)
    xx = x.clone().requires_grad_()
    ref = sd_energy_by_hand(xx, tets, rinv, w)
    (gref,) = torch.autograd.grad(ref, xx)
    assert float(e) == pytest.approx(float(ref.detach()), rel=1e-12)
    torch.testing.assert_close(g, gref, rtol=1e-10, atol=1e-10 * float(gref.abs().max()))


# ---- the projected Hessian against the true one ------------------------------------------
def _dense(matvec, n):
    """(3n, 3n) matrix of a matrix-free product on (n, 3) vectors."""
    eye = torch.eye(3 * n, dtype=torch.float64)
    return torch.stack([matvec(eye[i].reshape(n, 3)).reshape(-1) for i in range(3 * n)], 1)


def _projected_and_true_hessians(x, tets, rinv, w, dev):
    n = x.shape[0]
    frames = ops.sd_hessian_frames(x.to(dev), tets.to(dev), rinv.to(dev), w.to(dev))
    hp = _dense(lambda v: ops.sd_hessian_vector(v.to(dev), tets.to(dev), *frames).cpu(), n)
    ht = torch.autograd.functional.hessian(
        lambda v: sd_energy_by_hand(v.reshape(n, 3), tets, rinv, w), x.reshape(-1))
    return hp, ht, [f.cpu() for f in frames]


@pytest.mark.parametrize("backend", BACKENDS)
def test_projected_hessian_is_the_true_hessian_where_nothing_is_clamped(backend, monkeypatch):
    dev = use_backend(backend, monkeypatch)
    g = torch.Generator().manual_seed(8)
    # Singular values >= 1.2: every twist eigenvalue 2 - 2(si^2 - si sj + sj^2)/(si sj)^3
    # is positive, so the projection changes nothing.
    sig = 1.2 + 0.8 * torch.rand(8, 3, generator=g, dtype=torch.float64)
    x, tets, rinv = known_deformation(sig, seed=8)
    w = 0.5 + torch.rand(8, generator=g, dtype=torch.float64)
    hp, ht, frames = _projected_and_true_hessians(x, tets, rinv, w, dev)
    off = ~torch.eye(3, dtype=torch.bool)
    assert bool((frames[3][:, off] > 0).all())                     # nothing clamped
    torch.testing.assert_close(hp, ht, rtol=0, atol=1e-10 * float(ht.abs().max()))


@pytest.mark.parametrize("reflected_frames", [False, True])
@pytest.mark.parametrize("backend", BACKENDS)
def test_projected_hessian_is_psd_projection_on_compressed_tets(backend, reflected_frames,
                                                                monkeypatch):
    """Compressed tets (singular values 0.4-0.9) have negative twist curvature: the true
    Hessian is indefinite, the projected one is positive semi-definite, and per tet it is
    the true Hessian in F with its negative eigenvalues set to zero, pulled back to x."""
    dev = use_backend(backend, monkeypatch)
    g = torch.Generator().manual_seed(9)
    k = 8
    sig = 0.4 + 0.5 * torch.rand(k, 3, generator=g, dtype=torch.float64)
    x, tets, rinv = known_deformation(sig, seed=9, reflected_frames=reflected_frames)
    w = 0.5 + torch.rand(k, generator=g, dtype=torch.float64)
    hp, ht, frames = _projected_and_true_hessians(x, tets, rinv, w, dev)
    assert bool((frames[3] == 0).any())                            # the clamp is exercised
    scale = float(ht.abs().max())
    assert float(torch.linalg.eigvalsh(ht).min()) < -1e-3 * scale
    assert float(torch.linalg.eigvalsh(hp).min()) >= -1e-10 * scale
    v = torch.randn(200, hp.shape[0], generator=g, dtype=torch.float64)
    assert bool((((v @ hp) * v).sum(1) >= -1e-10 * scale * (v * v).sum(1)).all())
    for t in range(k):
        # d vec(F) / d x of tet t (the map is linear), and the 9x9 Hessian of its density.
        idx = (3 * tets[t][:, None] + torch.arange(3)).reshape(-1)
        def f_of(xt, t=t):
            xx = x.clone()
            xx[tets[t]] = xt.reshape(4, 3)
            return ((xx[tets[t, 1:]] - xx[tets[t, :1]]).T @ rinv[t]).reshape(-1)
        dfdx = torch.autograd.functional.jacobian(f_of, x[tets[t]].reshape(-1))
        f = f_of(x[tets[t]].reshape(-1)).reshape(3, 3)
        hf = torch.autograd.functional.hessian(
            lambda ff: (ff ** 2).sum() + (torch.linalg.inv(ff.reshape(3, 3)) ** 2).sum(),
            f.reshape(-1))
        lam, q = torch.linalg.eigh(hf)
        hf_plus = q @ torch.diag(lam.clamp_min(0)) @ q.T
        torch.testing.assert_close(hp[idx][:, idx], w[t] * dfdx.T @ hf_plus @ dfdx,
                                   rtol=0, atol=1e-9 * scale)


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("dtype", DTYPES)
def test_opcheck(dtype, backend, monkeypatch):
    dev = use_backend(backend, monkeypatch)
    x, tets, rinv, _ = (t.to(dev) for t in random_mesh(k=10, dtype=dtype))
    p = torch.randn_like(x)
    torch.library.opcheck(ops.sd_density, (x.clone().requires_grad_(), tets, rinv))
    torch.library.opcheck(ops.sd_density_backward,
                          (torch.rand(10, dtype=dtype, device=dev), x, tets, rinv))
    torch.library.opcheck(ops.flip_free_step, (x, p, tets))
    w = torch.rand(10, dtype=dtype, device=dev)
    torch.library.opcheck(ops.sd_hessian_frames, (x, tets, rinv, w))
    torch.library.opcheck(ops.sd_hessian_frames, (x, tets, rinv, w, False))
    frames = ops.sd_hessian_frames(x, tets, rinv, w)
    torch.library.opcheck(ops.sd_hessian_vector, (p, tets, *frames))
    torch.library.opcheck(ops.template_density,
                          (x.clone().requires_grad_(), torch.zeros(len(x), dtype=dtype, device=dev),
                           torch.ones(len(x), dtype=dtype, device=dev)))


def test_empty_and_noncontiguous():
    x, tets, rinv, _ = random_mesh(k=8)
    empty_t = tets[:0]
    assert ops.sd_density(x, empty_t, rinv[:0]).shape == (0,)
    assert ops.flip_free_step(x, x, empty_t).shape == (0,)
    assert torch.equal(ops.sd_density_backward(torch.zeros(0, dtype=x.dtype), x, empty_t, rinv[:0]),
                       torch.zeros_like(x))
    assert all(f.shape == (0, 3, 3) for f in
               ops.sd_hessian_frames(x, empty_t, rinv[:0], torch.zeros(0, dtype=x.dtype)))
    xt = x.T.contiguous().T                        # same values, column-major strides
    assert not xt.is_contiguous()
    assert torch.allclose(ops.sd_density(xt, tets, rinv), ops.sd_density(x, tets, rinv))
    pt = (2 * x).T.contiguous().T
    assert torch.allclose(ops.flip_free_step(xt, pt, tets), ops.flip_free_step(x, 2 * x, tets))


# ---- the flip-free bound -----------------------------------------------------------------
def _det(verts, tets):
    e = verts[tets[:, 1:]] - verts[tets[:, :1]]
    return torch.linalg.det(e.double())


@pytest.mark.parametrize("dtype", DTYPES)
def test_bound_det_positive_below_and_zero_at(dtype):
    x, tets, rinv, _ = random_mesh(k=400, seed=3, dtype=dtype)
    g = torch.Generator().manual_seed(4)
    p = torch.randn(x.shape, generator=g, dtype=torch.float64).to(dtype)
    t = ops.flip_free_step(x, p, tets)
    assert t.dtype == torch.float64
    fin = torch.isfinite(t)
    assert fin.sum() > 100 and (~fin).sum() > 0       # both cases occur
    xd, pd = x.double(), p.double()
    d0 = _det(xd, tets)
    for frac in (0.0, 0.25, 0.5, 0.9, 0.999):
        tt = torch.where(fin, t * frac, torch.full_like(t, 1e3))
        dets = torch.stack([_det(xd + s * pd, tets[k:k + 1])[0] for k, s in enumerate(tt)])
        assert bool((dets > 0).all()), frac
    at = torch.stack([_det(xd + t[k] * pd, tets[k:k + 1])[0] for k in torch.nonzero(fin).flatten()])
    scale = d0[fin].abs() + 1e-12
    assert float((at.abs() / scale).max()) < 1e-6


def _brute_force_root(c):
    r = np.roots(c[::-1]) if c[3] != 0 else np.roots(np.trim_zeros(c[::-1], "f"))
    r = r[(np.abs(r.imag) <= 1e-9 * np.maximum(1, np.abs(r))) & (r.real > 0)].real
    return r.min() if len(r) else np.inf


def test_bound_matches_brute_force_with_degenerate_cubics():
    rng = np.random.default_rng(0)
    c = rng.normal(size=(3000, 4))
    c[:, 0] = np.abs(c[:, 0]) + 0.05
    c[0:300, 3] = 0.0                              # quadratic
    c[300:500, 2:] = 0.0                           # linear
    c[500:600, 1:] = 0.0                           # constant: no root
    c[600:800, 3] *= 1e-9                          # nearly quadratic: one root far away
    c[800:900] = np.array([1.0, -3.0, 3.0, -1.0])  # triple root at t = 1
    c[900:1000] = np.array([4.0, -4.0, 1.0, 0.0])  # double root at t = 2
    t = smallest_positive_root(torch.from_numpy(c)).numpy()
    ref = np.array([_brute_force_root(ci) for ci in c])
    # Roots beyond 1e7 natural scales count as none (step_bound.ROOT_EPS).
    both_inf = (np.isinf(ref) | (ref > 1e6)) & np.isinf(t)
    with np.errstate(invalid="ignore"):                       # inf - inf where both have none
        rel = np.abs(t - ref) / np.maximum(1.0, np.abs(ref))
    ok = both_inf | (rel < 1e-7)
    ok[800:1000] = np.abs(t[800:1000] - ref[800:1000]) < 1e-4   # multiple roots: cond. ~ eps^(1/m)
    assert ok.all(), np.flatnonzero(~ok)[:10]
    assert np.isinf(t[500:600]).all()
    # A multiple root is never overshot by more than its conditioning allows.
    assert (t[800:900] <= 1.0 + 1e-4).all() and (t[900:1000] <= 2.0 + 1e-4).all()


def test_bound_infinite_without_positive_root():
    m = TetMesh(UNIT, np.array([[0, 1, 2, 3]]))
    tets = torch.tensor(m.tets)
    x = torch.tensor(UNIT)
    # Growing the tet never flips it.
    assert math.isinf(ops.flip_free_step(x, x, tets).item())
    # Shrinking it to a point flips at t = 1 (triple root of (1 - t)^3).
    assert ops.flip_free_step(x, -x, tets).item() == pytest.approx(1.0, abs=1e-6)
    # Moving the apex down through the base: det = 1 - t.
    p = torch.zeros(4, 3, dtype=torch.float64)
    p[3, 2] = -1.0
    assert ops.flip_free_step(x, p, tets).item() == pytest.approx(1.0, rel=1e-12)


@pytest.mark.parametrize("backend", BACKENDS)
def test_least_bound_is_the_per_tet_minimum(backend, monkeypatch):
    # The solver's bound for one mesh on every backend (the CPU kernel; elsewhere the
    # per-tet op's minimum): that minimum exactly, inf for no tet, 0 with an inverted tet.
    device = use_backend(backend, monkeypatch)
    x, tets, _, _ = random_mesh(k=200, seed=4)
    x, tets = x.to(device), tets.to(device)
    p = torch.randn_like(x)
    least = ops.flip_free_step_min(x, p, tets)
    assert least.shape == () and least.dtype == torch.float64
    assert least.item() == ops.flip_free_step(x, p, tets).amin().item()
    assert math.isinf(ops.flip_free_step_min(x, p, tets[:0]).item())
    assert math.isinf(ops.flip_free_step_min(x, x, tets).item())          # growing
    inverted = tets.clone()
    inverted[7, 2], inverted[7, 3] = tets[7, 3], tets[7, 2]
    assert ops.flip_free_step_min(x, p, inverted).item() == 0.0


def test_bound_float32_positions_computed_in_float64():
    x, tets, _, _ = random_mesh(k=200, seed=5)
    p = torch.randn_like(x)
    t64 = ops.flip_free_step(x, p, tets)
    t32 = ops.flip_free_step(x.float(), p.float(), tets)
    fin = torch.isfinite(t64)
    assert t32.dtype == torch.float64
    assert torch.allclose(t32[fin], t64[fin], rtol=1e-4)


def _raw_kernel_args(name, device):
    """Arguments of the compiled kernel ``name`` (a 2-tet mesh) on ``device``."""
    x, tets, rinv, _ = random_mesh(k=2)
    w = torch.rand(2, dtype=x.dtype)
    frames = (rinv, rinv, rinv, rinv)
    csr = (torch.tensor([0, 1, 2], dtype=torch.int32), torch.tensor([0, 1], dtype=torch.int32),
           torch.ones(2, dtype=torch.float64))                 # the 2 x 2 identity
    b = torch.ones(2, 3, dtype=torch.float64)
    empty = (torch.tensor([0, 0, 0], dtype=torch.int32), torch.zeros(0, dtype=torch.int32),
             torch.zeros(0, dtype=torch.float64))              # strictly triangular: none
    perm = torch.arange(2)
    n = x.shape[0]                                             # newton_pcg: one row a vertex
    none_n = (torch.zeros(n + 1, dtype=torch.int32), torch.zeros(0, dtype=torch.int32),
              torch.zeros(0, dtype=torch.float64))
    identity_lu = (*none_n, *none_n, torch.ones(n, dtype=torch.float64), torch.arange(n),
                   torch.arange(n))
    args = {"amg_smooth_down": (*csr, *csr, b, 1), "amg_smooth_up": (*csr, *csr, b, b, b, 1),
            "lu_solve": (*empty, *empty, torch.ones(2, dtype=torch.float64), perm, perm, b),
            "sd_density": (x, tets, rinv), "sd_density_backward": (w, x, tets, rinv),
            "sd_energy_fused": (x, tets, rinv, w), "sd_energy_and_grad": (x, tets, rinv, w),
            "flip_free_step": (x, x, tets), "flip_free_step_min": (x, x, tets),
            "sd_hessian_vector": (x, tets, *frames),
            "sd_hessian_frames": (x, tets, rinv, w, True),
            "sd_hessian_blocks": frames,
            "ldl_factor": (*csr, perm), "nd_order": (*csr[:2], torch.zeros(0, dtype=torch.int64), 8),
            "newton_pcg": (x.double(), tets, *(f.double() for f in frames), *none_n,
                           torch.zeros(0, dtype=torch.int64), torch.zeros(n, dtype=torch.int64),
                           torch.ones(1, dtype=torch.float64), torch.zeros(1, dtype=torch.float64),
                           *identity_lu, 5, 0.05),
            "newton_pcg_amg": (x.double(), tets, *(f.double() for f in frames), *none_n,
                               torch.zeros(0, dtype=torch.int64), torch.zeros(n, dtype=torch.int64),
                               torch.ones(1, dtype=torch.float64), torch.zeros(1, dtype=torch.float64),
                               [], torch.eye(n, dtype=torch.float64),     # one level: the inverse
                               torch.zeros(0, dtype=torch.int64), torch.zeros(1, dtype=torch.int32),
                               torch.zeros(0, dtype=torch.int32), torch.zeros(0, dtype=torch.float64),
                               torch.zeros(n, 0, dtype=torch.float64),
                               torch.zeros(0, 0, dtype=torch.float64), 1, 5, 0.05)}[name]
    return tuple(a.to(device) if isinstance(a, torch.Tensor) else a for a in args)


def test_kernel_lookup_follows_the_dispatcher():
    # _ext.kernel(name, device) must say exactly whether the dispatcher can run the compiled
    # kernel on that device: a wrong answer either sends every op to the torch fallback
    # (silently) or calls a kernel that is not there (NotImplementedError).
    from torch_flatten import _ext
    if not _ext.extension_loaded():
        pytest.skip("torch_flatten._C not built (or TORCH_FLATTEN_NO_EXT)")
    devices = ["cpu", "meta"] + (["cuda"] if torch.cuda.is_available() else [])
    for device in devices:
        dev = torch.device(device)
        for name in _ext.KERNELS:
            raw = getattr(torch.ops.torch_flatten_C, name)
            try:
                raw(*_raw_kernel_args(name, dev))
                runs = True
            except NotImplementedError:
                runs = False
            assert (_ext.kernel(name, dev) is not None) == runs, (name, device)
            if runs:
                assert ops._kernel(name, dev) is raw.default
        assert _ext.has_kernel(dev) == (torch_flatten.backend(device) != "torch")
    assert _ext.has_kernel(torch.device("cpu"))            # every build has the CPU kernels
    assert not _ext.has_kernel(torch.device("meta"))       # fake tensors: register_fake only
    if torch.version.cuda is None:                         # a CPU-only torch cannot build .cu
        assert torch_flatten.backend("cuda") == "torch"


# ---- argument checks: the same on both backends ------------------------------------------
def _bad_inputs():
    """(call, message) pairs: each call is refused with exactly that message."""
    x, tets, rinv, _ = random_mesh(k=6)
    n = len(x)
    w = torch.rand(len(tets), dtype=x.dtype)
    from torch_flatten.symmetric_dirichlet import sd_projected_hessian_frames
    frames = sd_projected_hessian_frames(x, tets, rinv, w)
    neg, big = tets.clone(), tets.clone()
    neg[2, 3] = -1                                 # would wrap to the last vertex in torch
    big[4, 0] = n
    out = f"outside [0, {n})"
    return [
        (lambda: ops.sd_density(x, neg, rinv), f"sd_density: tets[2] has a vertex index {out}"),
        (lambda: ops.sd_density(x, big, rinv), f"sd_density: tets[4] has a vertex index {out}"),
        (lambda: ops.sd_density_backward(w, x, neg, rinv),
         f"sd_density_backward: tets[2] has a vertex index {out}"),
        (lambda: ops.sd_energy_fused(x, neg, rinv, w),
         f"sd_energy_fused: tets[2] has a vertex index {out}"),
        (lambda: ops.sd_energy_and_grad(x, big, rinv, w),
         f"sd_energy_and_grad: tets[4] has a vertex index {out}"),
        (lambda: ops.flip_free_step(x, x, neg), f"flip_free_step: tets[2] has a vertex index {out}"),
        (lambda: ops.sd_hessian_vector(x, neg, *frames),
         f"sd_hessian_vector: tets[2] has a vertex index {out}"),
        (lambda: ops.sd_density(x, tets.int(), rinv), "sd_density: tets must be int64"),
        (lambda: ops.sd_density(x, tets, rinv.float()), "sd_density: rest_inv dtype must match verts"),
        (lambda: ops.sd_density(x, tets, rinv[:-1]), "sd_density: rest_inv must be (K, 3, 3)"),
        (lambda: ops.sd_density(x[:, :2], tets, rinv), "sd_density: verts must be (N, 3)"),
        (lambda: ops.sd_density(x.half(), tets, rinv.half()),
         "sd_density: verts must be float32 or float64"),
        (lambda: ops.sd_density_backward(w[:-1], x, tets, rinv),
         "sd_density_backward: grad_density must be (K,)"),
        (lambda: ops.sd_energy_fused(x, tets, rinv, w.float()),
         "sd_energy_fused: weights dtype must match verts"),
        (lambda: ops.flip_free_step(x, x[:-1], tets), "flip_free_step: direction must have verts' shape"),
        (lambda: ops.sd_hessian_vector(x, tets, frames[0][:-1], *frames[1:]),
         "sd_hessian_vector: u must be (K, 3, 3)"),
        (lambda: ops.sd_hessian_frames(x, big, rinv, w),
         f"sd_hessian_frames: tets[4] has a vertex index {out}"),
        (lambda: ops.sd_hessian_frames(x, tets, rinv[:-1], w),
         "sd_hessian_frames: rest_inv must be (K, 3, 3)"),
        (lambda: ops.sd_hessian_frames(x, tets, rinv, w[:-1]),
         "sd_hessian_frames: weights must be (K,)"),
        (lambda: ops.sd_hessian_frames(x, tets, rinv, w.float()),
         "sd_hessian_frames: weights dtype must match verts"),
    ]


@pytest.mark.parametrize("backend", ["cpp", "torch"])
def test_bad_arguments_same_error_on_both_backends(backend, monkeypatch):
    from torch_flatten import _ext
    if backend == "cpp":
        if not _ext.extension_loaded():
            pytest.skip("torch_flatten._C not built (or TORCH_FLATTEN_NO_EXT)")
        assert ops._kernel("sd_density", torch.device("cpu")) is not None
    else:
        monkeypatch.setattr(ops, "_kernel", lambda name, device: None)
    for call, msg in _bad_inputs():
        with pytest.raises(RuntimeError) as info:
            call()
        assert str(info.value).startswith(msg), (str(info.value), msg)


@pytest.mark.parametrize("backend", ["cpp", "torch"])
def test_index_check_skipped_for_fake_tensors(backend, monkeypatch):
    # Tracing sees no values: the data-dependent check must not break compilation, and
    # the compiled call still checks the real tensors.
    from torch_flatten import _ext
    if backend == "cpp" and not _ext.extension_loaded():
        pytest.skip("torch_flatten._C not built (or TORCH_FLATTEN_NO_EXT)")
    if backend == "torch":
        monkeypatch.setattr(ops, "_kernel", lambda name, device: None)
    x, tets, rinv, _ = random_mesh(k=6)
    traced = torch.compile(ops.sd_density, fullgraph=True, backend="eager")
    torch.testing.assert_close(traced(x, tets, rinv), ops.sd_density(x, tets, rinv))
    bad = tets.clone()
    bad[1, 1] = -1
    with pytest.raises(RuntimeError, match=r"tets\[1\] has a vertex index outside"):
        traced(x, bad, rinv)


def test_a_fresh_process_solves_without_importing_dynamo():
    # torch.library imports torch._dynamo on an op's first call (seconds); the ops defer
    # that until something loads it.  A whole small solve must not pull it in.
    import os
    import subprocess
    import sys
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    code = ("import sys, torch_flatten as tf\n"
            "from torch_flatten.phantoms import curved_slab_mesh\n"
            "v, t, _ = curved_slab_mesh(shape='bowl', radius=60.0)\n"
            "r = tf.flatten_mesh(v, t, voxel_size=2.0, max_iter=3)\n"
            "print(r.metrics['flipped_tets'], 'torch._dynamo' in sys.modules)\n")
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([root, os.environ.get("PYTHONPATH", "")]))
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         env=env, timeout=300)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["0", "False"]


def test_ops_go_through_dynamo_disable_once_dynamo_is_loaded():
    # After torch._dynamo is imported the backends take torch's own path
    # (torch._dynamo.disable, made once), with the same values.
    import torch._dynamo  # noqa: F401
    from torch_flatten.symmetric_dirichlet import edge_matrices, sd_density_reference
    g = torch.Generator().manual_seed(3)
    verts = torch.rand(5, 3, generator=g, dtype=torch.float64)
    tets = torch.tensor([[0, 1, 2, 3], [1, 2, 3, 4]])
    ri = torch.linalg.inv(edge_matrices(verts + 0.1 * torch.rand(5, 3, generator=g,
                                                                  dtype=torch.float64), tets))
    ref = sd_density_reference(verts, tets, ri)
    assert torch.allclose(ops.sd_density(verts, tets, ri), ref, rtol=1e-12)
    for wrapper in ops.sd_density._backend_fns.values():
        hook = getattr(wrapper.__wrapped__, "__dynamo_disable")
        assert hook.__kwdefaults__["_disabled"], "the dynamo-disabled path was not taken"


def test_index_check_sees_every_change_of_a_reused_tets_tensor():
    # The CPU index check is not repeated for the same unmodified tensor; an in-place
    # change (version counter), another tensor or another vertex count is checked again.
    x, tets, rinv, _ = random_mesh(k=6)
    ops.sd_density(x, tets, rinv)
    ops.sd_density(x, tets, rinv)
    tets[2, 3] = x.shape[0]
    with pytest.raises(RuntimeError, match=r"tets\[2\] has a vertex index outside"):
        ops.sd_density(x, tets, rinv)
    tets[2, 3] = 0
    ops.sd_density(x, tets, rinv)
    with pytest.raises(RuntimeError, match=r"tets\[\d\] has a vertex index outside"):
        ops.sd_density(x[:3], tets, rinv)
    bad = tets.clone()
    bad[1, 0] = -1
    with pytest.raises(RuntimeError, match=r"sd_density: tets\[1\] has a vertex index outside"):
        ops.sd_density(x, bad, rinv)
