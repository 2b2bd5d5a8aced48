"""FlipFreeGD, flatten_mesh / flatten_batch and relax on phantoms with known geometry."""
import numpy as np
import pytest
import torch

import torch_flatten as tf
from torch_flatten import ops
from torch_flatten.phantoms import curved_slab_mesh
from torch_flatten.template import FETAL, MATERNAL

SMALL = dict(semi_axes=(30.0, 20.0), half_thickness=6.0, spacing=5.0, layers=2, radius=60.0)


def min_det(x, tets):
    x = torch.as_tensor(x, dtype=torch.float64)
    e = x[torch.as_tensor(tets)][:, 1:] - x[torch.as_tensor(tets)][:, :1]
    return float(torch.linalg.det(e).min())


@pytest.fixture(scope="module")
def bowl():
    return curved_slab_mesh(shape="bowl", **SMALL)


@pytest.mark.parametrize("method", ["preconditioned", "lbfgs", "newton"])
def test_converges_flip_free_and_monotone(bowl, method):
    v, t, truth = bowl
    dets = []
    r = tf.flatten_mesh(v, t, voxel_size=2.0, method=method, tol=1e-4,
                        callback=lambda it, x, opt: dets.append(min_det(x, t)))
    assert r.converged and r.stop_reason == "grad_norm" and r.grad_norm < 1e-4
    assert min(dets) > 0                                  # no inverted tet at any iterate
    e = np.array([h["energy"] for h in r.history])
    assert np.all(np.diff(e) <= 1e-12 * e[:-1])          # monotone
    assert all(h["step"] <= 0.9 * h["max_step"] + 1e-15 for h in r.history)
    assert r.metrics["flipped_tets"] == 0
    # The template is met: fetal side up at +h, maternal at -h, well under a voxel.
    assert r.metrics["template_distance_vox"]["median"] < 0.5   # sub-voxel at lambda = 1
    assert r.verts[r.labels == FETAL, 2].mean() > 0 > r.verts[r.labels == MATERNAL, 2].mean()


@pytest.mark.slow          # plain descent to 1e-5: thousands of iterations
def test_preconditioned_and_plain_descent_agree(bowl):
    v, t, truth = bowl
    pre = tf.flatten_mesh(v, t, voxel_size=2.0, method="preconditioned", tol=1e-7, fit_h=False)
    gd = tf.flatten_mesh(v, t, voxel_size=2.0, method="gd", tol=1e-5, max_iter=5000, fit_h=False)
    assert gd.converged and pre.converged
    e_pre, e_gd = pre.metrics["energy"], gd.metrics["energy"]
    assert abs(e_pre - e_gd) / e_pre < 1e-6
    assert pre.iterations * 5 < gd.iterations
    assert np.abs(pre.verts - gd.verts).max() < 0.05 * SMALL["spacing"]


@pytest.mark.slow          # solves to 1e-7
@pytest.mark.parametrize("method", ["lbfgs", "newton"])
def test_stronger_directions_reach_the_reference_minimum(bowl, method):
    v, t, _ = bowl
    ref = tf.flatten_mesh(v, t, voxel_size=2.0, method="preconditioned", tol=1e-7)
    r = tf.flatten_mesh(v, t, voxel_size=2.0, method=method, tol=1e-7)
    assert r.converged and r.iterations < ref.iterations
    assert abs(r.metrics["energy"] - ref.metrics["energy"]) < 1e-9 * ref.metrics["energy"]


def test_newton_hessian_matches_finite_differences(bowl):
    from torch_flatten.energy import FlattenEnergy
    from torch_flatten.optim import DirectionContext, NewtonDirection
    v, t, _ = bowl
    part = {"rest": v, "tets": t, "tet_weight": np.full(len(t), 1.0 / len(t)),
            "target": np.zeros(len(v)), "vert_weight": np.zeros(len(v))}
    energy = FlattenEnergy.concatenate([part])
    # A pure stretch (singular values >= 1.1): every twist eigenvalue is positive, so
    # the projection changes nothing and the Hessian must be the exact one.
    x = torch.from_numpy(v * np.array([1.3, 1.2, 1.1]))
    d = NewtonDirection()
    d.setup(DirectionContext(vert_mesh=energy.vert_mesh, n_meshes=1, energy=energy,
                             laplacian=energy.laplacian(), vert_weight=np.zeros(len(v))))
    dv = torch.randn(x.shape, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    hv = d.hessian_vector(dv, d._eigensystem(x))

    def grad(p):
        p = p.clone().requires_grad_(True)
        energy(p).sum().backward()
        return p.grad

    eps = 1e-6
    fd = (grad(x + eps * dv) - grad(x - eps * dv)) / (2 * eps)
    assert torch.allclose(hv, fd, rtol=1e-5, atol=1e-8 * float(fd.abs().max()))


def test_float32_hessian_model_in_a_float64_solve(bowl):
    """``model_dtype=float32``: the frames in float32, the product equal to the float64
    model's to float32 rounding, the solve at the float64 model's minimum; frames that
    overflow float32 (a tet squashed to 1e-11) are float64 ones."""
    from torch_flatten.energy import FlattenEnergy
    from torch_flatten.optim import DirectionContext, NewtonDirection
    v, t, _ = bowl
    part = {"rest": v, "tets": t, "tet_weight": np.full(len(t), 1.0 / len(t)),
            "target": np.zeros(len(v)), "vert_weight": np.zeros(len(v))}
    energy = FlattenEnergy.concatenate([part])
    ctx = DirectionContext(vert_mesh=energy.vert_mesh, n_meshes=1, energy=energy,
                           laplacian=energy.laplacian(), vert_weight=np.zeros(len(v)))
    d32, d64 = NewtonDirection(model_dtype=torch.float32), NewtonDirection()
    d32.setup(ctx), d64.setup(ctx)
    x = torch.from_numpy(v * np.array([1.3, 0.8, 1.1]))
    e32, e64 = d32._eigensystem(x), d64._eigensystem(x)
    assert e32[0].dtype == torch.float32 and e64[0].dtype == torch.float64
    dv = torch.randn(x.shape, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    h32, h64 = d32.hessian_vector(dv, e32), d64.hessian_vector(dv, e64)
    assert h32.dtype == torch.float64
    err = float((h32 - h64).abs().max() / h64.abs().max())
    assert 0 < err < 1e-5                       # float32 rounding, not another operator
    squashed = torch.from_numpy(v * np.array([1.0, 1.0, 1e-11]))
    assert d32._eigensystem(squashed)[0].dtype == torch.float64
    ends = [tf.flatten_mesh(v, t, voxel_size=2.0, tol=1e-8, method=m)
            for m in (NewtonDirection(model_dtype=torch.float32), NewtonDirection())]
    for r in ends:
        assert r.converged and r.metrics["flipped_tets"] == 0
    en32, en64 = (r.metrics["energy"] for r in ends)
    assert abs(en32 - en64) < 1e-11 * en64


def test_fitted_h_is_optimal(bowl):
    from torch_flatten.mesh import TetMesh
    v, t, truth = bowl
    r = tf.flatten_mesh(v, t, voxel_size=2.0, tol=1e-8)
    assert r.metrics["h_fitted"] and r.converged
    # Stationarity in h: h is the area-weighted mean of +z (fetal) and -z (maternal).
    a = TetMesh(v, t).normalized_boundary_areas()
    f, m = r.labels == FETAL, r.labels == MATERNAL
    h_star = ((a[f] * r.verts[f, 2]).sum() - (a[m] * r.verts[m, 2]).sum()) / (a[f].sum() + a[m].sum())
    assert abs(r.h - h_star) < 1e-6
    # And no fixed h nearby does better.
    for dh in (-0.5, 0.5):
        fixed = tf.flatten_mesh(v, t, voxel_size=2.0, h=r.h + dh, labels=r.labels, tol=1e-8)
        assert fixed.metrics["energy"] > r.metrics["energy"]


def test_tol_zero_runs_exactly_max_iter(bowl):
    v, t, _ = bowl
    r = tf.flatten_mesh(v, t, voxel_size=2.0, method="gd", tol=0, max_iter=7)
    assert r.iterations == 7 and len(r.history) == 7 and not r.converged


def test_given_labels_and_h_used_as_is(bowl):
    v, t, truth = bowl
    lab = truth["labels"]
    r6 = tf.flatten_mesh(v, t, labels=lab, h=6.0, voxel_size=2.0)
    r5 = tf.flatten_mesh(v, t, labels=lab, h=5.0, voxel_size=2.0)
    assert np.array_equal(r6.labels, lab) and r6.h == 6.0 and r5.h == 5.0
    # With the true h the sides land on the planes; a smaller h squeezes them (the
    # distortion term resists, so they settle between).
    assert abs(np.median(r6.verts[lab == FETAL, 2]) - 6.0) < 0.25
    assert abs(np.median(r6.verts[lab == MATERNAL, 2]) + 6.0) < 0.25
    assert 5.0 < np.median(r5.verts[lab == FETAL, 2]) < np.median(r6.verts[lab == FETAL, 2])


def test_swap_sides_turns_the_placenta_over(bowl):
    v, t, truth = bowl
    a = tf.flatten_mesh(v, t, voxel_size=2.0)
    b = tf.flatten_mesh(v, t, voxel_size=2.0, swap_sides=True)
    assert a.metrics["sides"]["swapped"] is False and b.metrics["sides"]["swapped"] is True
    assert a.metrics["sides"]["ambiguous"] is False      # a bowl's vote is decisive
    np.testing.assert_array_equal(b.labels, tf.sides.swap_sides(a.labels))
    # The true maternal side is now the one on the fetal plane (+h), and vice versa.
    tl = truth["labels"]
    assert np.median(a.verts[tl == MATERNAL, 2]) < 0 < np.median(b.verts[tl == MATERNAL, 2])
    assert np.median(b.verts[tl == FETAL, 2]) < 0
    assert b.metrics["flipped_tets"] == 0 and b.converged
    # Given labels can be swapped too.
    c = tf.flatten_mesh(v, t, labels=tl, voxel_size=2.0, swap_sides=True)
    np.testing.assert_array_equal(c.labels, tf.sides.swap_sides(tl))
    assert c.metrics["sides"] == {"source": "given", "swapped": True}


def test_deterministic(bowl):
    v, t, _ = bowl
    a = tf.flatten_mesh(v, t, voxel_size=2.0, max_iter=30)
    b = tf.flatten_mesh(v, t, voxel_size=2.0, max_iter=30)
    assert np.array_equal(a.verts, b.verts)


def test_batch_equals_single_solves(bowl):
    v, t, _ = bowl
    v2, t2, _ = curved_slab_mesh(shape="wrap", **SMALL)
    singles = [tf.flatten_mesh(vv, tt, voxel_size=2.0, method="lbfgs") for vv, tt in [(v, t), (v2, t2)]]
    batch = tf.flatten_batch([(v, t), (v2, t2)], voxel_size=2.0, method="lbfgs")
    for s, b in zip(singles, batch):
        assert b.converged and b.iterations == s.iterations
        assert np.allclose(b.verts, s.verts, atol=1e-9)


def test_float32_solve(bowl):
    v, t, _ = bowl
    r = tf.flatten_mesh(v, t, voxel_size=2.0, dtype=torch.float32, tol=1e-3)
    assert r.metrics["flipped_tets"] == 0
    assert r.metrics["template_distance_vox"]["median"] < 0.5


def test_flipfreegd_generic_closure_never_inverts():
    # A plain torch.optim usage: squash a tet mesh towards a plane with a barrier energy.
    v, t, _ = curved_slab_mesh(shape="flat", **SMALL)
    tets = torch.from_numpy(t)
    rest = torch.from_numpy(v)
    rinv = torch.linalg.inv((rest[tets][:, 1:] - rest[tets][:, :1]).transpose(1, 2))
    x = rest.clone().requires_grad_(True)
    opt = tf.FlipFreeGD([x], tets, "gd")

    def closure():
        e = ops.sd_energy(x, tets, rinv, torch.full((len(t),), 1e-3, dtype=torch.float64)) \
            + (x[:, 2] ** 2).sum()
        if torch.is_grad_enabled():
            e.backward()
        return e

    e0 = closure().item()
    for _ in range(30):
        opt.step(closure)
        assert min_det(x.detach(), t) > 0
    assert opt.history[-1]["energy"].item() < e0


class _ShortStep:
    """A deliberately short descent direction (-0.002 g) with a unit first step."""
    name, unit_step, needs_laplacian, needs_energy = "short", True, False, False

    def __init__(self, expand):
        self.expand_step = expand

    def setup(self, ctx):
        pass

    def __call__(self, x, g):
        return -0.002 * g

    def update(self, s, y, accepted):
        pass

    def reset(self, meshes):
        pass


@pytest.mark.parametrize("expand", [False, True])
def test_accepted_unit_steps_expand_while_the_energy_falls(expand):
    """With expand_step the accepted step t is doubled while E(x0 + t p) keeps falling:
    checked by evaluating the energy at t/2, t and 2t directly."""
    v, t, _ = curved_slab_mesh(shape="flat", **SMALL)
    tets = torch.from_numpy(t)
    rest = torch.from_numpy(v)
    rinv = torch.linalg.inv((rest[tets][:, 1:] - rest[tets][:, :1]).transpose(1, 2))
    w = torch.full((len(t),), 1e-3, dtype=torch.float64)
    x = rest.clone().requires_grad_(True)
    opt = tf.FlipFreeGD([x], tets, _ShortStep(expand))

    def energy_at(y):
        return (ops.sd_energy(y, tets, rinv, w) + (y[:, 2] ** 2).sum()).item()

    def closure():
        e = ops.sd_energy(x, tets, rinv, w) + (x[:, 2] ** 2).sum()
        if torch.is_grad_enabled():
            e.backward()
        return e

    for _ in range(3):
        x0 = x.detach().clone()
        opt.zero_grad()
        closure()
        p = -0.002 * x.grad.detach()
        opt.zero_grad()
        opt.step(closure)
        step = float(opt.history[-1]["step"])
        bound = float(opt.history[-1]["max_step"])
        assert min_det(x.detach(), t) > 0
        assert torch.allclose(x.detach(), x0 + step * p, rtol=0, atol=1e-12)
        if not expand:
            assert step == 1.0
            continue
        assert step in (1.0, 2.0, 4.0, 8.0, 16.0)
        e = energy_at(x0 + step * p)
        if step > 1:
            assert e < energy_at(x0 + step / 2 * p)
        if step < 16 and 2 * step <= opt.fraction * bound:
            assert energy_at(x0 + 2 * step * p) >= e
    if expand:
        assert float(opt.history[0]["step"]) > 1     # the short step did grow


class _ScaledNewton(_ShortStep):
    """``alpha`` times the Newton step of ``E = sum |x - a|^2`` (``-g / 2``)."""

    def __init__(self, alpha):
        super().__init__(True)
        self.alpha = alpha

    def __call__(self, x, g):
        return -0.5 * self.alpha * g


@pytest.mark.parametrize("alpha, want_step, want_evals", [(1.0, 1.0, 2), (0.25, 4.0, 5)])
def test_a_unit_step_is_doubled_only_where_a_quadratic_fit_says_it_pays(alpha, want_step,
                                                                         want_evals):
    """On a quadratic, ``p = alpha`` times Newton's step lowers E by ``(1 - alpha / 2)
    |slope|`` at t = 1, and E(2) < E(1) exactly when alpha < 2/3.  Newton's own step (a
    decrease of |slope| / 2, under EXPAND_MIN_DECREASE) is taken without a doubling trial:
    one gradient and one energy evaluation.  A quarter step doubles to 4 (alpha t = 1, the
    minimum), 8 (back at E(0)) refused: three trials more.  The map is a rigid shift, so
    no tet bounds the step."""
    v, t, _ = curved_slab_mesh(shape="flat", **SMALL)
    tets = torch.from_numpy(t)
    a = torch.from_numpy(v).clone()
    a[:, 2] += 0.3
    x = torch.from_numpy(v).clone().requires_grad_(True)
    opt = tf.FlipFreeGD([x], tets, _ScaledNewton(alpha))
    evals = []

    def closure():
        evals.append(torch.is_grad_enabled())
        e = ((x - a) ** 2).sum()
        if torch.is_grad_enabled():
            e.backward()
        return e

    e0 = closure().item()
    x.grad = None
    evals.clear()
    opt.step(closure)
    assert float(opt.history[-1]["step"]) == want_step
    assert len(evals) == want_evals
    assert float(((x.detach() - a) ** 2).sum()) == pytest.approx(
        e0 * (1 - alpha * want_step) ** 2, rel=1e-9)


def test_relax_recovers_rigid_map_from_twist():
    v, t, _ = curved_slab_mesh(semi_axes=(30.0, 15.0), half_thickness=5.0, spacing=5.0,
                               layers=2, shape="flat")
    # Twist 90 degrees about the long (x) axis and compress: injective but distorted.
    ang = (v[:, 0] - v[:, 0].min()) / np.ptp(v[:, 0]) * (np.pi / 2)
    y, z = v[:, 1], v[:, 2]
    twisted = np.stack([0.8 * v[:, 0], np.cos(ang) * y - np.sin(ang) * z,
                        np.sin(ang) * y + np.cos(ang) * z], 1)
    r = tf.relax(twisted, t, v, tol=1e-9, max_iter=500)
    assert r.converged
    assert abs(r.energy - 6.0) < 1e-6
    # Rigid: all Jacobians are rotations.
    from torch_flatten.metrics import tet_jacobians
    j = tet_jacobians(v, r.verts, t)
    assert np.allclose(np.linalg.det(j), 1.0, atol=1e-4)


def test_relax_target_energy_and_fixed():
    v, t, _ = curved_slab_mesh(semi_axes=(20.0, 15.0), half_thickness=5.0, spacing=5.0,
                               layers=2, shape="flat")
    start = v * np.array([1.3, 1.0, 0.8])
    fixed = np.flatnonzero(v[:, 0] == v[:, 0].min())
    r = tf.relax(start, t, v, fixed=fixed, target_energy=6.05, method="preconditioned")
    assert r.stop_reason == "target_energy" and r.energy <= 6.05
    assert np.array_equal(r.verts[fixed], start[fixed])


def test_relax_rejects_inverted_start():
    v, t, _ = curved_slab_mesh(semi_axes=(20.0, 15.0), half_thickness=5.0, spacing=5.0,
                               layers=2, shape="flat")
    with pytest.raises(ValueError, match="not injective"):
        tf.relax(v * np.array([1.0, 1.0, -1.0]), t, v)


# ---- the solver's building blocks --------------------------------------------------------
def _svd_cases(dtype=torch.float64):
    g = torch.Generator().manual_seed(3)
    n = 400
    rand = torch.randn(n, 3, 3, generator=g, dtype=dtype)
    q = torch.linalg.qr(torch.randn(n, 3, 3, generator=g, dtype=dtype))[0]
    eye = torch.eye(3, dtype=dtype)
    return {"random": rand,
            "identity": eye.expand(n, 3, 3).clone(),
            "near_identity": eye + 1e-9 * torch.randn(n, 3, 3, generator=g, dtype=dtype),
            "repeated": q @ torch.diag(torch.tensor([2.0, 2.0, 0.5], dtype=dtype)) @ q.transpose(1, 2),
            "nearly_flat": rand @ torch.diag(torch.tensor([1.0, 1.0, 1e-6], dtype=dtype))}


@pytest.mark.parametrize("case", ["random", "identity", "near_identity", "repeated", "nearly_flat"])
def test_rotation_svd3_is_an_svd_with_rotations(case):
    from torch_flatten.symmetric_dirichlet import det3, rotation_svd3
    f = _svd_cases()[case]
    u, s, v = rotation_svd3(f, chunk=128)          # several chunks
    eye = torch.eye(3, dtype=f.dtype)
    scale = float(f.abs().max())
    assert torch.allclose(u @ torch.diag_embed(s) @ v.transpose(1, 2), f, atol=1e-13 * scale)
    assert torch.allclose(u.transpose(1, 2) @ u, eye, atol=1e-13)
    assert torch.allclose(v.transpose(1, 2) @ v, eye, atol=1e-13)
    assert torch.allclose(det3(u), torch.ones(len(f), dtype=f.dtype), atol=1e-13)
    assert torch.allclose(det3(v), torch.ones(len(f), dtype=f.dtype), atol=1e-13)
    # Singular values: LAPACK's, sorted, with the reflection in the sign of the last.
    ref = torch.linalg.svdvals(f)
    assert torch.allclose(s.abs(), ref, atol=1e-13 * scale)
    assert torch.equal(s[:, 2] < 0, det3(f) < 0)


def _energy_of(v, t, fit_h, n=1):
    from torch_flatten.energy import FlattenEnergy
    g = np.random.default_rng(0)
    parts = []
    for b in range(n):
        sign = np.where(v[:, 2] > v[:, 2].mean(), 1.0, -1.0)
        parts.append({"rest": v * (1 + 0.1 * b), "tets": t, "tet_weight": g.uniform(0.5, 1.5, len(t)) / len(t),
                      "target": sign * 3.0, "vert_weight": g.uniform(0, 1, len(v)) / len(v),
                      "fit_h": fit_h, "h0": 2.5, "side_sign": sign})
    return FlattenEnergy.concatenate(parts)


@pytest.mark.parametrize("fit_h,n", [(False, 1), (True, 1), (True, 2)])
def test_energy_and_grad_equals_autograd_of_the_energy(bowl, fit_h, n):
    v, t, _ = bowl
    energy = _energy_of(v, t, fit_h, n)
    g = torch.Generator().manual_seed(1)
    x = (energy.rest * torch.tensor([1.2, 0.9, 0.7], dtype=torch.float64)
         + 0.01 * torch.randn(energy.rest.shape, generator=g, dtype=torch.float64))
    xr = x.clone().requires_grad_(True)
    ref = energy(xr)
    ref.sum().backward()
    e, grad = energy.energy_and_grad(x)
    assert e.shape == (n,) and torch.allclose(e, ref.detach(), rtol=1e-13)
    assert torch.allclose(grad, xr.grad, rtol=1e-11, atol=1e-13 * float(xr.grad.abs().max()))


@pytest.mark.parametrize("fit_h,n", [(False, 1), (True, 1), (True, 2)])
def test_line_search_energy_is_the_energy_and_grad_energy(bowl, fit_h, n):
    """FlattenEnergy.value (the closure's energy under no_grad): for one float64 mesh
    bitwise the energy that energy_and_grad gives at the same point (so a trial of step 0
    would read no change), equal to self(x) to rounding, inf once a tet is inverted; a
    batch and float32 take self(x) itself."""
    v, t, _ = bowl
    energy = _energy_of(v, t, fit_h, n)
    g = torch.Generator().manual_seed(2)
    # self(x) sums the same terms another way: on the fitted-h mesh it differs in the
    # last bit at some of these points, where value() must not.
    sums_differ = False
    for _ in range(8):
        x = energy.rest * 1.1 + 0.01 * torch.randn(energy.rest.shape, generator=g,
                                                    dtype=torch.float64)
        got = energy.value(x)
        assert got.dtype == torch.float64 and got.shape == (n,)
        assert torch.allclose(got, energy(x), rtol=1e-13)
        if n == 1:
            assert torch.equal(got, energy.energy_and_grad(x)[0])
            sums_differ |= not torch.equal(energy(x), got)
        else:
            assert torch.equal(got, energy(x))
    assert sums_differ or n > 1 or not fit_h
    bad = x.clone()
    k = energy.tets[0]
    bad[k[0]] = 2 * bad[k[1:]].mean(0) - bad[k[0]]            # first tet through its face
    assert bool(torch.isinf(energy.value(bad)[0]))


def test_directions_follow_the_protocol_and_name_what_they_need(bowl):
    from torch_flatten.optim import DIRECTIONS, Direction
    for name, cls in DIRECTIONS.items():
        d = cls()
        assert isinstance(d, Direction) and d.name == name
    assert DIRECTIONS["newton"]().needs_energy and DIRECTIONS["newton"]().needs_laplacian
    assert not DIRECTIONS["gd"]().needs_laplacian
    v, t, _ = bowl
    x = torch.from_numpy(v).clone().requires_grad_(True)
    with pytest.raises(tf.ArgumentError, match="energy"):
        tf.FlipFreeGD([x], torch.from_numpy(t), "newton")
    with pytest.raises(tf.ArgumentError, match="laplacian"):
        tf.FlipFreeGD([x], torch.from_numpy(t), "preconditioned")


def test_laplacian_preconditioner_inverts_its_matrix(bowl):
    """apply_inverse against a dense solve of c L + T (+ the regularising shift)."""
    from torch_flatten.optim import DirectionContext, LaplacianDirection
    v, t, _ = bowl
    energy = _energy_of(v, t, fit_h=True)
    d = LaplacianDirection()
    d.setup(DirectionContext(vert_mesh=energy.vert_mesh, n_meshes=1,
                             laplacian=energy.laplacian(),
                             vert_weight=energy.vert_weight.numpy(),
                             template_hessian=energy.template_hessian()))
    lap = 8.0 * energy.laplacian().toarray()
    p = lap + energy.template_hessian().toarray() + 1e-9 * lap.diagonal().mean() * np.eye(len(lap))
    b = np.random.default_rng(2).normal(size=(len(lap), 3))
    got = d.apply_inverse(torch.from_numpy(b)).numpy()
    assert np.allclose(p @ got, b, atol=1e-8 * np.abs(b).max())


@pytest.mark.parametrize("family", __import__("torch_flatten.phantoms", fromlist=["FAMILIES"]).FAMILIES)
def test_float32_meets_the_float64_tolerance_on_every_family(family):
    """float32 reaches the same gradient-norm tolerance (the paper's 1e-4) within 2x the
    float64 iterations, injective, at the float64 energy to float32 rounding."""
    from torch_flatten import phantoms as P
    v, t, _ = P.phantom_mesh(P.make_family(family, 0), spacing=6.0, layers=2)
    r64 = tf.flatten_mesh(v, t, voxel_size=3.0, tol=1e-4)
    r32 = tf.flatten_mesh(v, t, voxel_size=3.0, tol=1e-4, dtype=torch.float32, max_iter=100)
    assert r64.converged and r32.converged and r32.grad_norm < 1e-4
    assert r32.iterations <= 2 * r64.iterations
    assert r32.metrics["flipped_tets"] == 0 and min_det(r32.verts, t) > 0
    assert abs(r32.metrics["energy"] - r64.metrics["energy"]) < 1e-5 * r64.metrics["energy"]


def _newton_cg_steps(v, t, preconditioner, **newton):
    """The Newton direction after one setup on the bowl's energy, and its (x, g) at rest
    moved off the minimum (a stretch), for calling it by hand."""
    from torch_flatten.energy import FlattenEnergy
    from torch_flatten.optim import DirectionContext, NewtonDirection
    part = {"rest": v, "tets": t, "tet_weight": np.full(len(t), 1.0 / len(t)),
            "target": np.zeros(len(v)), "vert_weight": np.zeros(len(v))}
    energy = FlattenEnergy.concatenate([part])
    x = torch.from_numpy(v * np.array([1.3, 1.2, 1.1]))
    _, g = energy.energy_and_grad(x)
    return energy, x, g, lambda tol: _setup(NewtonDirection(**newton), energy, v, tol,
                                            preconditioner)


def _setup(d, energy, v, tol, preconditioner):
    from torch_flatten.optim import DirectionContext
    d.setup(DirectionContext(vert_mesh=energy.vert_mesh, n_meshes=1, energy=energy,
                             laplacian=energy.laplacian(), vert_weight=np.zeros(len(v)),
                             preconditioner=preconditioner, tol=tol))
    return d


def test_newton_cg_stops_at_a_share_of_the_gradient_tolerance(bowl):
    """CG need not drive its residual (about the next gradient) far below the solver's
    tolerance: with ``tol_share * tol`` above the first residual it stops after one
    iteration, with no tolerance it runs on to its relative rule."""
    from torch_flatten.optim import NewtonDirection
    v, t, _ = bowl
    energy, x, g, make = _newton_cg_steps(v, t, "lu", forcing=1e-6, tol_share=0.3,
                                          model_stop=0.0)
    gn = float(torch.linalg.norm(g))
    loose, exact = make(3.0 * gn / 0.3), make(0.0)
    p_loose, p_exact = loose(x, g), exact(x, g)
    assert loose.cg_iterations == [1]
    assert exact.cg_iterations[0] > 1
    # both are descent directions; the full solve satisfies H p = -g to the forcing
    assert float((g * p_loose).sum()) < 0 and float((g * p_exact).sum()) < 0
    eig = exact._eigensystem(x)
    res = torch.linalg.norm(exact.hessian_vector(p_exact, eig) + g)
    assert float(res) <= 1e-6 * gn * 1.0001 or exact.cg_iterations[0] == exact.cg_max
    # and the rule is off when asked: tol_share=0 ignores the tolerance
    off = _setup(NewtonDirection(forcing=1e-6, tol_share=0.0, model_stop=0.0), energy, v,
                 3.0 * gn / 0.3, "lu")
    off(x, g)
    assert off.cg_iterations == exact.cg_iterations


def test_newton_cg_rule_follows_the_preconditioner(bowl):
    """The model test's constant depends on whether the preconditioner is exact; the
    residual test is off by default; arguments override both."""
    from torch_flatten.optim import FORCING, MODEL_STOP
    v, t, _ = bowl
    _, x, g, make = _newton_cg_steps(v, t, "lu")
    d = make(0.0)
    assert d.preconditioner.exact and d.model_stop == MODEL_STOP[True] == 0.05
    assert d.forcing == FORCING[True] == 0.0
    _, x, g, make = _newton_cg_steps(v, t, "amg")
    d = make(0.0)
    assert d.preconditioner.exact is False and d.model_stop == MODEL_STOP[False] == 0.02
    assert d.forcing == FORCING[False] == 0.0
    _, x, g, make = _newton_cg_steps(v, t, "amg", forcing=0.3, model_stop=0.1)
    d = make(0.0)
    assert d.forcing == 0.3 and d.model_stop == 0.1


def _quadratic_model(x, g, eig, energy, v, preconditioner, its):
    """Q(p_i) = g.p_i + p_i.H p_i / 2 at CG's i-th iterate, i = 0..its, each iterate from a
    fresh CG capped at i iterations with every other stopping test off."""
    from torch_flatten.optim import NewtonDirection
    qs = [0.0]
    for i in range(1, its + 1):
        di = _setup(NewtonDirection(cg_max=i, forcing=0.0, tol_share=0.0, model_stop=0.0),
                    energy, v, 0.0, preconditioner)
        pi = di(x, g)
        assert di.cg_iterations == [i]
        qs.append(float((g * pi).sum() + 0.5 * (pi * di.hessian_vector(pi, eig)).sum()))
    return qs, pi


@pytest.mark.parametrize("preconditioner", ["lu", "amg"])
def test_newton_cg_stops_when_the_quadratic_model_stalls(bowl, preconditioner):
    """CG stops at the first iteration i where i (Q_i - Q_{i-1}) / Q_i <= model_stop, Q
    the quadratic model evaluated from its definition at every iterate (not from CG's
    recurrence), and returns that iterate."""
    from torch_flatten.optim import NewtonDirection
    v, t, _ = bowl
    c = 0.05
    energy, x, g, make = _newton_cg_steps(v, t, preconditioner, forcing=0.0, tol_share=0.0,
                                          model_stop=c)
    d = make(0.0)
    p = d(x, g)
    its = d.cg_iterations[0]
    assert 2 <= its < d.cg_max
    qs, p_its = _quadratic_model(x, g, d._eigensystem(x), energy, v, preconditioner, its)
    test = [i * (qs[i] - qs[i - 1]) / qs[i] for i in range(1, its + 1)]
    assert all(q < 0 for q in qs[1:]) and all(a > b for a, b in zip(qs, qs[1:]))
    assert all(s > c for s in test[:-1]), test
    assert test[-1] <= c, test
    assert torch.equal(p, p_its)
    # off: CG runs on past that iteration (to the cap here: no other test is on)
    off = _setup(NewtonDirection(forcing=0.0, tol_share=0.0, model_stop=0.0), energy, v, 0.0,
                 preconditioner)
    off(x, g)
    assert off.cg_iterations[0] > its


@pytest.mark.parametrize("bad", [-0.1, float("nan"), float("inf"), "0.1", True])
def test_newton_cg_constants_refuse_bad_values(bad):
    from torch_flatten.optim import NewtonDirection
    for key in ("forcing", "model_stop"):
        with pytest.raises(tf.ArgumentError, match=key):
            NewtonDirection(**{key: bad})


# ---- the Hessian-weighted preconditioner (NewtonDirection(reweight_after=...)) ------------
@pytest.fixture(scope="module")
def small_tube():
    # A slab wrapped ~290 degrees (benchmark.py's "tube" at a coarse spacing): its Hessian
    # is far from the rest Laplacian, so CG works hard with the rest metric.
    return curved_slab_mesh(semi_axes=(95.0, 45.0), half_thickness=8.0, spacing=7.0,
                            layers=2, shape="wrap", radius=37.0)[:2]


@pytest.mark.parametrize("preconditioner", ["lu", "amg"])
def test_newton_reweighting_reaches_the_same_minimum_with_fewer_cg(small_tube, preconditioner):
    from torch_flatten.optim import NewtonDirection
    v, t = small_tube
    runs = {}
    for ra in (None, 0):
        d = NewtonDirection(reweight_after=ra)
        r = tf.flatten_mesh(v, t, voxel_size=3.0, method=d, preconditioner=preconditioner)
        assert r.converged and r.metrics["flipped_tets"] == 0
        assert d.reweighting == (ra is not None)
        runs[ra] = (r, sum(d.cg_iterations))
    (plain, cg_plain), (weighted, cg_weighted) = runs[None], runs[0]
    assert weighted.metrics["energy"] == pytest.approx(plain.metrics["energy"], rel=1e-6)
    assert cg_weighted < 0.8 * cg_plain


def test_newton_reweighting_starts_after_a_step_reaches_its_threshold(small_tube):
    from torch_flatten.optim import NewtonDirection
    v, t = small_tube
    seen = []

    class Spy(NewtonDirection):
        def _reweight(self, eig):
            seen.append(len(self.cg_iterations))      # the steps done before this one
            super()._reweight(eig)

    d = Spy(reweight_after=20)
    r = tf.flatten_mesh(v, t, voxel_size=3.0, method=d, preconditioner="amg")
    assert r.converged
    first = next(i for i, c in enumerate(d.cg_iterations) if c >= 20)
    assert seen == list(range(first + 1, len(d.cg_iterations)))


@pytest.mark.parametrize("bad", [-1, 2.5, True, "30"])
def test_newton_reweight_after_refuses_bad_values(bad):
    from torch_flatten.optim import NewtonDirection
    with pytest.raises(tf.ArgumentError, match="reweight_after"):
        NewtonDirection(reweight_after=bad)
