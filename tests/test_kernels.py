"""Fused kernels of torch_flatten._C (``torch.ops.torch_flatten_C.*``) against the
pure-torch references (torch_flatten.symmetric_dirichlet / torch_flatten.step_bound).

Parametrised over dtype x device (CUDA skipped without a GPU and a CUDA build); well-shaped
and badly shaped tets (near-degenerate, inverted, huge aspect), shared connectivity,
empty and non-contiguous inputs, ``opcheck`` of the Python custom ops with the extension
active, and bitwise determinism of the CPU kernels.
"""
from __future__ import annotations

import math

import pytest
import torch

from torch_flatten import _ext, ops
from torch_flatten.step_bound import det_cubic_coefficients, flip_free_step_reference
from torch_flatten.symmetric_dirichlet import (edge_matrices, jacobians,
                                               sd_density_backward_reference,
                                               sd_density_reference, sd_energy_fused_reference,
                                               sd_hessian_vector_reference,
                                               sd_projected_hessian_frames)

from kernel_params import C, DEVICES, DTYPES, RTOL, requires_extension

pytestmark = requires_extension


@pytest.fixture(autouse=True)
def _seed():
    """Every test draws the same numbers whatever runs before it."""
    torch.manual_seed(0)


# ---- meshes ------------------------------------------------------------------------------
def kuhn_grid(n=(6, 5, 4), jitter=0.15, seed=0, dtype=torch.float64):
    """Structured grid of n cells, 6 Kuhn tets per cube, jittered, positively oriented."""
    g = torch.Generator().manual_seed(seed)
    nx, ny, nz = n
    idx = torch.arange((nx + 1) * (ny + 1) * (nz + 1)).reshape(nx + 1, ny + 1, nz + 1)
    corners = []
    for dx in (0, 1):
        for dy in (0, 1):
            for dz in (0, 1):
                corners.append(idx[dx:nx + dx, dy:ny + dy, dz:nz + dz].reshape(-1))
    corners = torch.stack(corners, 1)                       # (cells, 8), bit order dx dy dz
    kuhn = []
    import itertools
    for perm in itertools.permutations(range(3)):
        p = [0, 0, 0]
        path = [0]
        for ax in perm:
            p[ax] = 1
            path.append(p[0] * 4 + p[1] * 2 + p[2])
        kuhn.append(path)
    tets = corners[:, torch.tensor(kuhn)].reshape(-1, 4)
    gx, gy, gz = torch.meshgrid(torch.arange(nx + 1.0), torch.arange(ny + 1.0),
                                torch.arange(nz + 1.0), indexing="ij")
    rest = torch.stack([gx, gy, gz], -1).reshape(-1, 3).double()
    rest = rest + jitter * (torch.rand(rest.shape, generator=g, dtype=torch.float64) - 0.5)
    det = torch.linalg.det(edge_matrices(rest, tets))
    neg = det < 0
    tets[neg, 2], tets[neg, 3] = tets[neg, 3].clone(), tets[neg, 2].clone()
    return rest.to(dtype), tets


def rest_inverse(rest, tets):
    return torch.linalg.inv(edge_matrices(rest.double(), tets)).to(rest.dtype)


def deformed(rest, seed=1, amount=0.1):
    """A smooth deformation of the rest pose (a bend and a shear) plus a little noise."""
    g = torch.Generator().manual_seed(seed)
    x = rest.double().clone()
    x[:, 2] += 0.05 * x[:, 0] ** 2
    x[:, 0] += 0.3 * x[:, 1]
    x = x + amount * (torch.rand(x.shape, generator=g, dtype=torch.float64) - 0.5)
    return x.to(rest.dtype)


def disjoint_tets(kind, k=400, seed=0, dtype=torch.float64):
    """k tets with 4 private vertices each: rest (4k, 3), current (4k, 3), tets (k, 4).

    kind: "well" (near-regular), "degenerate" (current tet flattened to relative height
    1e-6), "inverted" (every other current tet mirrored), "aspect" (rest and current
    stretched by up to 1e4 along random axes).
    """
    g = torch.Generator().manual_seed(seed)
    reg = torch.tensor([[0.0, 0, 0], [1, 0, 0], [0.5, math.sqrt(3) / 2, 0],
                        [0.5, math.sqrt(3) / 6, math.sqrt(2.0 / 3.0)]], dtype=torch.float64)

    def rand(*shape):
        return torch.rand(*shape, generator=g, dtype=torch.float64)

    rest = reg[None] + 0.2 * (rand(k, 4, 3) - 0.5)
    a = torch.eye(3, dtype=torch.float64) + 0.3 * (rand(k, 3, 3) - 0.5)
    cur = rest @ a.transpose(1, 2) + rand(k, 1, 3)
    if kind == "degenerate":
        cur[:, 3, 2] = cur[:, :3, 2].mean(1) + 1e-6 * (rand(k) + 0.1)
    elif kind == "inverted":
        cur[::2, :, 2] *= -1.0
    elif kind == "aspect":
        s = torch.diag_embed(10.0 ** (4 * rand(k, 3)))
        rest = rest @ s
        cur = cur @ torch.diag_embed(10.0 ** (4 * rand(k, 3)))
    elif kind != "well":
        raise ValueError(kind)
    tets = torch.arange(4 * k).reshape(k, 4)
    det = torch.linalg.det(edge_matrices(rest.reshape(-1, 3), tets))
    swap = det < 0
    tets[swap, 2], tets[swap, 3] = tets[swap, 3].clone(), tets[swap, 2].clone()
    return rest.reshape(-1, 3).to(dtype), cur.reshape(-1, 3).to(dtype), tets


def random_shared(n_verts=300, k=3000, seed=0, dtype=torch.float64):
    """Random tets over a shared vertex set (many tets per vertex, random order)."""
    g = torch.Generator().manual_seed(seed)
    t = torch.randint(0, n_verts, (2 * k, 4), generator=g)
    s = t.sort(1).values
    t = t[(s[:, 1:] != s[:, :-1]).all(1)][:k]
    rest = torch.rand(n_verts, 3, generator=g, dtype=torch.float64)
    det = torch.linalg.det(edge_matrices(rest, t))
    t = t[det.abs() > 1e-4]
    neg = torch.linalg.det(edge_matrices(rest, t)) < 0
    t[neg, 2], t[neg, 3] = t[neg, 3].clone(), t[neg, 2].clone()
    cur = rest + 0.01 * torch.rand(rest.shape, generator=g, dtype=torch.float64)
    return rest.to(dtype), cur.to(dtype), t


KINDS = ["grid", "shared", "well", "degenerate", "inverted", "aspect"]


def make_case(kind, dtype, device):
    if kind == "grid":
        rest, tets = kuhn_grid(dtype=dtype)
        cur = deformed(rest)
    elif kind == "shared":
        rest, cur, tets = random_shared(dtype=dtype)
    else:
        rest, cur, tets = disjoint_tets(kind, dtype=dtype)
    ri = rest_inverse(rest, tets)
    return cur.to(device), tets.to(device), ri.to(device)


def rel_close(actual, expected, rtol, what=""):
    """Finite entries relatively close (scaled by the largest magnitude for vectors);
    non-finite entries at the same places with the same values."""
    actual, expected = actual.cpu(), expected.cpu()
    fin = torch.isfinite(expected)
    assert torch.equal(torch.isfinite(actual), fin), f"{what}: finiteness differs"
    assert torch.equal(actual[~fin].nan_to_num(nan=7.0), expected[~fin].nan_to_num(nan=7.0)), \
        f"{what}: non-finite values differ"
    if fin.any():
        err = (actual[fin] - expected[fin]).abs()
        scale = expected[fin].abs()
        assert (err <= rtol * scale + rtol * 1e-3 * scale.max()).all(), (
            f"{what}: max rel err {(err / scale.clamp_min(1e-300)).max().item():.3e}")


# ---- sd_density ---------------------------------------------------------------------------
# One tolerance per dtype, whatever the kind: kernel and reference run the same
# operations in the same order, so they differ by rounding alone, a few ulps even on
# near-degenerate (det ~1e-6), inverted and 1e4-aspect tets (measured: <= 6.6e-16 in
# float64, <= 5e-7 in float32, densities and gradients).  Conditioning enters the error
# against exact arithmetic, not the parity; RTOL leaves 1000x (float64) / 20x headroom.
@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("kind", KINDS)
def test_sd_density_matches_reference(kind, dtype, device):
    x, tets, ri = make_case(kind, dtype, device)
    got = C.sd_density(x, tets, ri)
    assert got.dtype == dtype and got.shape == (tets.shape[0],) and got.device == x.device
    rel_close(got, sd_density_reference(x, tets, ri), RTOL[dtype], "sd_density")
    if kind == "inverted":
        assert torch.isinf(got[::2]).all() and torch.isfinite(got[1::2]).all()


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("kind", KINDS)
def test_sd_density_backward_matches_reference(kind, dtype, device):
    x, tets, ri = make_case(kind, dtype, device)
    g = torch.Generator().manual_seed(3)
    gd = torch.rand(tets.shape[0], generator=g, dtype=torch.float64).to(dtype).to(device)
    gd[::5] = 0
    got = C.sd_density_backward(gd, x, tets, ri)
    assert got.dtype == dtype and got.shape == x.shape
    exp = sd_density_backward_reference(gd, x, tets, ri)
    # Vertex sums: compare against the scale of the whole field (sums of mixed signs).
    err = (got - exp).abs().max().item()
    scale = exp.abs().max().item()
    assert err <= RTOL[dtype] * scale, f"max err {err:.3e} vs scale {scale:.3e}"


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("dtype", DTYPES)
def test_backward_zero_weight_inverted_tets_contribute_exact_zero(dtype, device):
    rest, cur, tets = disjoint_tets("inverted", k=50, dtype=dtype)
    ri = rest_inverse(rest, tets)
    x, tets, ri = cur.to(device), tets.to(device), ri.to(device)
    gd = torch.ones(tets.shape[0], dtype=dtype, device=device)
    gd[::2] = 0                                    # exactly the inverted tets
    x[tets[0, 3]] = x[tets[0, 0]]                  # and one of them fully collapsed (det 0)
    got = C.sd_density_backward(gd, x, tets, ri)
    assert (got[tets[::2].reshape(-1)] == 0).all()
    assert torch.isfinite(got).all()
    e, g2 = C.sd_energy_and_grad(x, tets, ri, gd)
    assert torch.isfinite(e) and torch.equal(g2[tets[::2].reshape(-1)],
                                             torch.zeros_like(g2[tets[::2].reshape(-1)]))


# ---- fused energy --------------------------------------------------------------------------
@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("kind", ["grid", "shared", "inverted"])
def test_sd_energy_fused_matches_reference(kind, dtype, device):
    x, tets, ri = make_case(kind, dtype, device)
    w = torch.rand(tets.shape[0], dtype=torch.float64).to(dtype).to(device)
    d = sd_density_reference(x.double(), tets, ri.double())
    if kind == "inverted":
        assert torch.isinf(C.sd_energy_fused(x, tets, ri, w)).item()
    w = torch.where(torch.isfinite(d), w, torch.zeros_like(w))   # inverted tets: weight 0
    exp = torch.where(w != 0, w.double() * d, torch.zeros_like(d)).sum()
    e = C.sd_energy_fused(x, tets, ri, w)
    assert e.dim() == 0 and e.dtype == dtype
    rtol = RTOL[dtype] * (1 if dtype == torch.float64 else 10)
    assert abs(e.item() - exp.item()) <= rtol * abs(exp.item())
    ref = sd_energy_fused_reference(x, tets, ri, w)         # in x's dtype, in torch's order
    assert abs(e.item() - ref.item()) <= rtol * abs(exp.item())
    e2, g2 = C.sd_energy_and_grad(x, tets, ri, w)
    assert e2.item() == e.item()
    g1 = C.sd_density_backward(w, x, tets, ri)
    if device == "cpu":                      # same per-corner values, same gather order
        assert torch.equal(g2, g1)
    else:                                    # atomicAdd order differs
        torch.testing.assert_close(g2, g1)


# ---- flip_free_step ------------------------------------------------------------------------
@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("kind", KINDS)
def test_flip_free_step_matches_reference(kind, dtype, device):
    x, tets, _ = make_case(kind, dtype, device)
    g = torch.Generator().manual_seed(5)
    scale = (x.double().max(0).values - x.double().min(0).values).max().item()
    p = (scale * torch.randn(x.shape, generator=g, dtype=torch.float64)).to(dtype).to(device)
    p[: x.shape[0] // 7] = 0                     # some tets with a zero direction (t = inf)
    got = C.flip_free_step(x, p, tets)
    assert got.dtype == torch.float64 and got.shape == (tets.shape[0],)
    exp = flip_free_step_reference(x, p, tets)
    assert torch.equal(got == 0, exp == 0) and (got >= 0).all()
    rel_close(got, exp, RTOL[torch.float64], "flip_free_step")   # inf at the same tets too


def diagonal_cubic_tets(b):
    """One disjoint unit-corner tet per row of ``b`` (k, 3) with the direction diag(b):
    det(I + t diag(b)) = prod(1 + t b_i).  Returns (x, p, tets)."""
    k = b.shape[0]
    x = torch.zeros(4 * k, 3, dtype=torch.float64)
    p = torch.zeros(4 * k, 3, dtype=torch.float64)
    for j in range(3):
        x[4 * torch.arange(k) + j + 1, j] = 1.0
        p[4 * torch.arange(k) + j + 1, j] = b[:, j]
    return x, p, torch.arange(4 * k).reshape(k, 4)


@pytest.mark.parametrize("device", DEVICES)
def test_flip_free_step_degenerate_cubics(device):
    """det(I + t diag(b)) = prod(1 + t b_i): simple, double (tangent) and triple roots,
    linear and constant determinants; kernel == reference == the known answer."""
    b = torch.tensor([[-1.0, 0.5, 0.25],     # simple root t = 1
                      [-0.5, -0.5, 1.0],     # double root t = 2
                      [-1.0, -1.0, -1.0],    # triple root t = 1
                      [-0.25, 0.0, 0.0],     # linear: t = 4
                      [0.5, 0.0, 0.0],       # linear, root negative: inf
                      [0.0, 0.0, 0.0],       # constant: inf
                      [0.5, 0.5, 0.5],       # all roots negative: inf
                      [-2.0, -1e-9, 3.0]],   # nearly quadratic: t = 0.5
                     dtype=torch.float64)
    x, p, tets = diagonal_cubic_tets(b)
    off = torch.randn(1, 3, dtype=torch.float64)      # translation changes nothing
    x, p, tets = (x + off).to(device), p.to(device), tets.to(device)
    got = C.flip_free_step(x, p, tets)
    exp = flip_free_step_reference(x, p, tets)
    known = torch.tensor([1.0, 2.0, 1.0, 4.0, math.inf, math.inf, math.inf, 0.5],
                         dtype=torch.float64)
    rel_close(got, exp, 1e-12, "kernel vs reference")
    rel_close(got, known, 1e-4, "kernel vs known roots")   # multiple roots: ~eps^(1/m)


@pytest.mark.parametrize("device", DEVICES)
def test_flip_free_step_mixed_dtypes_and_bound_is_tight(device):
    rest, tets = kuhn_grid(dtype=torch.float64)
    x = deformed(rest).to(device)
    g = torch.Generator().manual_seed(11)
    p = torch.randn(x.shape, generator=g, dtype=torch.float32).to(device)
    tets = tets.to(device)
    t = C.flip_free_step(x, p, tets)
    torch.testing.assert_close(t, flip_free_step_reference(x, p, tets), rtol=1e-11, atol=0)
    # det(A + t B) vanishes at the returned finite steps, relative to the size of the
    # cubic's terms there (t reaches ~1e3 where d3 is tiny).
    fin = torch.isfinite(t)
    a = edge_matrices(x, tets)[fin]
    b = edge_matrices(p.double(), tets)[fin]
    tt = t[fin]
    det_t = torch.linalg.det(a + tt[:, None, None] * b)
    co = det_cubic_coefficients(a, b)
    size = sum((co[:, i] * tt ** i).abs() for i in range(4))
    assert (det_t.abs() <= 1e-10 * size).all()


# ---- flip_free_step_min (CPU only) --------------------------------------------------------
def _least_step(x, p, tets):
    """The independent expectation: the per-tet kernel's steps and their minimum."""
    s = C.flip_free_step(x, p, tets)
    return s.amin().item() if len(s) else math.inf


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("kind", KINDS)
def test_flip_free_step_min_is_the_least_per_tet_step(kind, dtype):
    """Bitwise the minimum of flip_free_step, whatever tet holds it: the tets are put in
    an order where the least step comes first, last and in between, so that the roots
    skipped against the running minimum vary, and directions from tiny (no root below
    many tets' steps) to large (most tets inverted early)."""
    x, tets, _ = make_case(kind, dtype, "cpu")
    g = torch.Generator().manual_seed(3)
    scale = (x.double().max(0).values - x.double().min(0).values).max().item()
    for amount in (1e-3, 0.05, 1.0):
        p = (amount * scale * torch.randn(x.shape, generator=g, dtype=torch.float64)).to(dtype)
        per_tet = C.flip_free_step(x, p, tets)
        order = torch.argsort(per_tet)                       # least first
        for perm in (order, order.flip(0), torch.randperm(len(tets), generator=g)):
            t = tets[perm]
            got = C.flip_free_step_min(x, p, t)
            assert got.dtype == torch.float64 and got.shape == ()
            assert got.item() == _least_step(x, p, t)


def test_flip_free_step_min_where_steps_sit_just_above_the_least():
    """det(I + t diag(b)): tet k has its step at 1 + k * 1e-9 (b = -1 / step in x), so
    every root after the first lies within rounding of the running minimum and none
    may be skipped wrongly; a tet with no positive root (all b >= 0) and one whose
    negative terms are small against 1 at the minimum are skipped rightly."""
    steps = 1.0 + 1e-9 * torch.arange(64, dtype=torch.float64)
    b = torch.zeros(66, 3, dtype=torch.float64)
    b[:64, 0] = -1.0 / steps
    b[:64, 1:] = torch.rand(64, 2, dtype=torch.float64)
    b[64] = torch.tensor([0.5, 0.0, 2.0])                  # no positive root: inf
    b[65] = torch.tensor([-1e-3, 0.3, -1e-4])              # step ~1e3
    k = b.shape[0]
    x, p, tets = diagonal_cubic_tets(b)
    for perm in (torch.arange(k), torch.arange(k).flip(0)):
        got = C.flip_free_step_min(x, p, tets[perm]).item()
        assert got == _least_step(x, p, tets[perm])
        assert got == pytest.approx(1.0, rel=1e-12)
    assert C.flip_free_step_min(x, p, tets[64:]).item() == _least_step(x, p, tets[64:])
    assert C.flip_free_step_min(x, p, tets[64:65]).item() == math.inf


def test_flip_free_step_min_inverted_empty_nan_and_threads():
    """0 where a tet is inverted (wherever it sits), inf for no tet, NaN directions as the
    per-tet kernel has them; the same number on one thread and on two over a mesh of
    several tasks (the kernel's grain is 32,768 tets); bad indices raise."""
    rest, tets = kuhn_grid(n=(18, 18, 18))                  # 34,992 tets
    x = deformed(rest)
    g = torch.Generator().manual_seed(2)
    p = 0.05 * torch.randn(x.shape, generator=g, dtype=torch.float64)
    n = torch.get_num_threads()
    try:
        got = []
        for threads in (1, 2):
            torch.set_num_threads(threads)
            got.append(C.flip_free_step_min(x, p, tets).item())
    finally:
        torch.set_num_threads(n)
    assert got[0] == got[1] == _least_step(x, p, tets)
    flipped = tets.clone()
    flipped[-1, 2], flipped[-1, 3] = tets[-1, 3], tets[-1, 2]
    assert C.flip_free_step_min(x, p, flipped).item() == 0.0
    assert C.flip_free_step_min(x, p, flipped.flip(0)).item() == 0.0
    assert C.flip_free_step_min(x, p, tets[:0]).item() == math.inf
    q = p.clone()
    q[tets[5]] = math.nan
    assert C.flip_free_step_min(x, q, tets).item() == _least_step(x, q, tets)
    bad = tets.clone()
    bad[-1, 0] = x.shape[0]
    with pytest.raises(RuntimeError, match="outside"):
        C.flip_free_step_min(x, p, bad)
    # The custom op: the kernel here, and the reference's minimum without the extension.
    assert ops.flip_free_step_min(x, p, tets).item() == got[0]
    assert ops.flip_free_step_min(x.float(), p, tets).item() == _least_step(x.float(), p, tets)
    xt, pt = x.t().contiguous().t(), p.t().contiguous().t()
    assert ops.flip_free_step_min(xt, pt, tets[::2]).item() == _least_step(x, p, tets[::2])


# ---- empty and non-contiguous -----------------------------------------------------------
@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("n_verts", [0, 5])
def test_empty_inputs(n_verts, dtype, device):
    x = torch.randn(n_verts, 3, dtype=dtype, device=device)
    tets = torch.empty(0, 4, dtype=torch.int64, device=device)
    ri = torch.empty(0, 3, 3, dtype=dtype, device=device)
    gd = torch.empty(0, dtype=dtype, device=device)
    assert C.sd_density(x, tets, ri).shape == (0,)
    g = C.sd_density_backward(gd, x, tets, ri)
    assert g.shape == (n_verts, 3) and (g == 0).all()
    s = C.flip_free_step(x, x, tets)
    assert s.shape == (0,) and s.dtype == torch.float64
    assert C.sd_energy_fused(x, tets, ri, gd).item() == 0.0
    e, g = C.sd_energy_and_grad(x, tets, ri, gd)
    assert e.item() == 0.0 and g.shape == (n_verts, 3) and (g == 0).all()


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("dtype", DTYPES)
def test_non_contiguous_inputs(dtype, device):
    x, tets, ri = make_case("grid", dtype, device)
    xt = x.t().contiguous().t()                          # (N, 3) with strides (1, N)
    big = torch.zeros(2 * tets.shape[0], 4, dtype=torch.int64, device=device)
    big[::2] = tets
    tets_s = big[::2]                                    # strided rows
    ri_t = ri.transpose(1, 2).contiguous().transpose(1, 2)
    gd = torch.rand(2 * tets.shape[0], dtype=dtype, device=device)[::2]
    assert not (xt.is_contiguous() or tets_s.is_contiguous() or ri_t.is_contiguous()
                or gd.is_contiguous())
    torch.testing.assert_close(C.sd_density(xt, tets_s, ri_t), C.sd_density(x, tets, ri),
                               rtol=0, atol=0)
    torch.testing.assert_close(C.sd_density_backward(gd, xt, tets_s, ri_t),
                               C.sd_density_backward(gd.contiguous(), x, tets, ri),
                               rtol=0 if device == "cpu" else None,
                               atol=0 if device == "cpu" else None)
    p = torch.randn(x.shape[1], x.shape[0], dtype=dtype, device=device).t()
    torch.testing.assert_close(C.flip_free_step(xt, p, tets_s),
                               C.flip_free_step(x, p.contiguous(), tets), rtol=0, atol=0)


def test_bad_arguments_raise():
    x, tets, ri = make_case("grid", torch.float64, "cpu")
    bad = tets.clone()
    bad[3, 1] = x.shape[0]
    with pytest.raises(RuntimeError, match="outside"):
        C.sd_density(x, bad, ri)
    with pytest.raises(RuntimeError, match="outside"):
        C.sd_density_backward(torch.ones(len(tets), dtype=x.dtype), x, bad, ri)
    with pytest.raises(RuntimeError, match="outside"):
        C.flip_free_step(x, x, -bad)
    with pytest.raises(RuntimeError, match="dtype"):
        C.sd_density(x, tets, ri.float())
    with pytest.raises(RuntimeError, match=r"\(K, 3, 3\)"):
        C.sd_density(x, tets, ri[:-1])
    with pytest.raises(RuntimeError, match="int64"):
        C.sd_density(x, tets.int(), ri)


# ---- the Python custom ops with the extension active -------------------------------------
@pytest.mark.slow          # opcheck of five ops, 10-20 s; the quick suite has test_ops
@pytest.mark.parametrize("device", DEVICES)
def test_opcheck_custom_ops_with_extension(device):
    assert _ext.backend(device) in ("cpp", "cuda")
    rest, tets = kuhn_grid(n=(2, 2, 1))
    ri = rest_inverse(rest, tets).to(device)
    x = deformed(rest).to(device).requires_grad_(True)
    tets = tets.to(device)
    gd = torch.rand(tets.shape[0], dtype=torch.float64, device=device)
    p = torch.randn(x.shape, dtype=torch.float64, device=device)
    w = torch.rand(tets.shape[0], dtype=torch.float64, device=device)
    torch.library.opcheck(torch.ops.torch_flatten.sd_density.default, (x, tets, ri))
    torch.library.opcheck(torch.ops.torch_flatten.sd_density_backward.default,
                          (gd, x.detach(), tets, ri))
    torch.library.opcheck(torch.ops.torch_flatten.flip_free_step.default,
                          (x.detach(), p, tets))
    torch.library.opcheck(torch.ops.torch_flatten.flip_free_step_min.default,
                          (x.detach(), p, tets))
    torch.library.opcheck(torch.ops.torch_flatten.sd_energy_fused.default,
                          (x, tets, ri, w.requires_grad_(True)))
    torch.library.opcheck(torch.ops.torch_flatten.sd_energy_and_grad.default,
                          (x.detach(), tets, ri, w.detach()))
    torch.library.opcheck(torch.ops.torch_flatten.sd_hessian_frames.default,
                          (x.detach(), tets, ri, w.detach(), True))


def test_autograd_through_ops_uses_kernel_and_matches_finite_differences():
    rest, tets = kuhn_grid(n=(2, 2, 2))
    ri = rest_inverse(rest, tets)
    x = deformed(rest, amount=0.05).requires_grad_(True)
    w = torch.rand(tets.shape[0], dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda v: ops.sd_density(v, tets, ri), (x,))
    assert torch.autograd.gradcheck(lambda v, ww: ops.sd_energy_fused(v, tets, ri, ww), (x, w))
    e, g = ops.sd_energy_and_grad(x.detach(), tets, ri, w.detach())
    (gx,) = torch.autograd.grad((w * ops.sd_density(x, tets, ri)).sum(), x)
    torch.testing.assert_close(g, gx, rtol=1e-12, atol=1e-12)


# ---- determinism -------------------------------------------------------------------------
def test_cpu_kernels_are_bitwise_deterministic_across_runs_and_thread_counts():
    rest, cur, tets = random_shared(n_verts=2000, k=60000, seed=7)
    ri = rest_inverse(rest, tets)
    gd = torch.rand(tets.shape[0], dtype=torch.float64)
    p = torch.randn(cur.shape, dtype=torch.float64)
    threads = torch.get_num_threads()
    fr = C.sd_hessian_frames(cur, tets, ri, gd, True)
    fr32 = [f.float() for f in fr]

    def run():
        return (C.sd_hessian_vector(p, tets, *fr), C.sd_hessian_vector(p.float(), tets, *fr32),
                C.sd_density(cur, tets, ri), C.sd_density_backward(gd, cur, tets, ri),
                C.flip_free_step(cur, p, tets), *C.sd_energy_and_grad(cur, tets, ri, gd),
                C.sd_energy_fused(cur, tets, ri, gd),
                *C.sd_hessian_frames(cur, tets, ri, gd, True),
                *C.sd_hessian_frames(cur.float(), tets, ri.float(), gd.float(), False))

    first = run()
    try:
        outs = [run() for _ in range(2)]
        torch.set_num_threads(1)
        outs.append(run())
    finally:
        torch.set_num_threads(threads)
    for other in outs:
        for a, b in zip(first, other):
            assert torch.equal(a, b)
    # The gather sums every vertex in tet order: the same as a serial index_add_.
    e, g = first[5], first[6]
    assert torch.equal(first[3], g) and e.item() == first[7].item()


# ---- sd_hessian_frames -------------------------------------------------------------------
def _frames_ref(x, tets, ri, w, clamp=True):
    return sd_projected_hessian_frames(x, tets, ri, w, clamp=clamp)


def _hvp(frames, x, tets, seed=4):
    """The Hessian-vector product of ``frames`` on a fixed random field (the reference
    product, so only the frames differ)."""
    g = torch.Generator().manual_seed(seed)
    v = torch.randn(x.shape, generator=g, dtype=torch.float64).to(x.dtype).to(x.device)
    return sd_hessian_vector_reference(v, tets, *frames)


def _assert_field_close(got, exp, rtol, what):
    err = (got - exp).abs().max().item()
    scale = exp.abs().max().item()
    assert err <= rtol * scale, f"{what}: max err {err:.3e} vs scale {scale:.3e}"


def _singular_gap(x, tets, ri):
    """(K,) smallest relative gap between the singular values of each tet's F."""
    s = torch.linalg.svdvals(jacobians(x.double().cpu(), tets.cpu(), ri.double().cpu()))
    return torch.minimum(s[:, 0] - s[:, 1], s[:, 1] - s[:, 2]) / s[:, 0]


# Frames: kernel and reference run the same Jacobi rotations in the same order, except
# that the kernel skips a rotation whose off-diagonal is below eps of its diagonal
# (a_pq^2 <= eps^2 a_pp a_qq) and stops per tet, where the reference rotates every pair
# until the whole batch has converged.  In float64, where the singular values are distinct,
# they agree to rounding (measured <= 8e-15 per tet); the Hessian-vector product they
# define agrees for every tet, repeated singular values included.  In float32 both are
# only as accurate as F's conditioning allows (up to 2e-3 of the product here, against the
# float64 reference), so the kernel is held to the reference's own float32 error.
FRAME_RTOL = 1e-10


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("clamp", [True, False])
def test_sd_hessian_frames_matches_reference(kind, clamp, dtype, device):
    x, tets, ri = make_case(kind, dtype, device)
    g = torch.Generator().manual_seed(2)
    w = torch.rand(tets.shape[0], generator=g, dtype=torch.float64).to(dtype).to(device)
    got = C.sd_hessian_frames(x, tets, ri, w, clamp)
    exp = _frames_ref(x, tets, ri, w, clamp)
    for a, b, name in zip(got, exp, ("u", "rv", "lam_sym", "lam_anti")):
        assert a.shape == b.shape == (tets.shape[0], 3, 3) and a.dtype == dtype, name
        assert a.device == x.device and a.is_contiguous(), name
    if clamp:
        assert (got[3] >= 0).all()
    if dtype == torch.float64:
        distinct = _singular_gap(x, tets, ri) > 1e-2
        assert distinct.sum() > tets.shape[0] // 4
        # Per tet, relative to the tet's largest entry (the eigenvalues span 1e-8..1e24).
        for a, b, name in zip(got, exp, ("u", "rv", "lam_sym", "lam_anti")):
            a, b = a.cpu()[distinct], b.cpu()[distinct]
            scale = b.abs().amax((1, 2), keepdim=True).clamp_min(1e-300)
            err = ((a - b).abs() / scale).max().item()
            assert err <= FRAME_RTOL, f"{name}: max rel err {err:.3e}"
        _assert_field_close(_hvp(got, x, tets), _hvp(exp, x, tets), 1e-10, "H v")
    else:
        # Products in float64 of float32 frames, against the float64 reference frames.
        x64, ri64, w64 = x.double(), ri.double(), w.double()
        truth = _hvp(_frames_ref(x64, tets, ri64, w64, clamp), x64, tets)
        scale = truth.abs().max().item()
        err_k = (_hvp([f.double() for f in got], x64, tets) - truth).abs().max().item()
        err_r = (_hvp([f.double() for f in exp], x64, tets) - truth).abs().max().item()
        assert err_k <= 2 * err_r + 1e-5 * scale, (err_k / scale, err_r / scale)


def _tets_with_singular_values(sig, seed=0, dtype=torch.float64, reflect=False):
    """Disjoint tets with F_k = P_k diag(sig_k) Q_k^T (P, Q random rotations; both
    reflections when ``reflect``, so det F > 0 still): (x, tets, rest_inv, F)."""
    g = torch.Generator().manual_seed(seed)
    sig = torch.as_tensor(sig, dtype=torch.float64)
    k = sig.shape[0]

    def rot():
        q, _ = torch.linalg.qr(torch.randn(k, 3, 3, generator=g, dtype=torch.float64))
        d = torch.linalg.det(q)
        q[:, :, 0] *= (d * (-1.0 if reflect else 1.0)).sign()[:, None]
        return q

    f = rot() @ torch.diag_embed(sig) @ rot().transpose(1, 2)
    rest = torch.tensor([[0.0, 0, 0], [1, 0, 0], [0.3, 0.9, 0], [0.2, 0.3, 0.8]],
                        dtype=torch.float64)
    rest = rest[None] + 0.1 * torch.rand(k, 4, 3, generator=g, dtype=torch.float64)
    cur = rest @ f.transpose(1, 2) + torch.rand(k, 1, 3, generator=g, dtype=torch.float64)
    tets = torch.arange(4 * k).reshape(k, 4)
    ri = torch.linalg.inv(edge_matrices(rest.reshape(-1, 3), tets))
    return cur.reshape(-1, 3).to(dtype), tets, ri.to(dtype), f


def _expected_eigenvalues(s, w, clamp=True):
    """lam_sym, lam_anti (K, 3, 3) of singular values s (K, 3), written out per entry."""
    k = s.shape[0]
    ls = torch.zeros(k, 3, 3, dtype=torch.float64)
    la = torch.zeros(k, 3, 3, dtype=torch.float64)
    for i in range(3):
        ls[:, i, i] = w * (2 + 6 / s[:, i] ** 4)
        for j in range(i + 1, 3):
            a, b = s[:, i], s[:, j]
            ls[:, i, j] = ls[:, j, i] = w * (2 + 2 * (a * a + a * b + b * b) / (a * b) ** 3)
            t = 2 - 2 * (a * a - a * b + b * b) / (a * b) ** 3
            la[:, i, j] = la[:, j, i] = w * (t.clamp_min(0) if clamp else t)
    return ls, la


SPECIAL = {
    "identity": [[1.0, 1.0, 1.0]] * 4,
    "repeated": [[2.0, 2.0, 1.0], [1.0, 0.5, 0.5], [0.7, 0.7, 0.7], [3.0, 1.0, 1.0]],
    "near-repeated": [[1.0, 1.0 + 1e-9, 0.5], [2.0, 1.0, 1.0 - 1e-7], [1.5, 1.5 + 1e-5, 1.5]],
    "flat": [[1.0, 1.0, 1e-4], [2.0, 0.5, 1e-3], [1.0, 0.9, 1e-5]],
    "compressed": [[0.5, 0.4, 0.3], [0.9, 0.6, 0.2]],      # twists clamped
    "distinct": [[1.7, 1.1, 0.6], [3.0, 2.0, 1.0]],
}


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("case", sorted(SPECIAL))
@pytest.mark.parametrize("reflect", [False, True])
def test_sd_hessian_frames_known_singular_values(case, reflect, dtype, device):
    """F = P diag(s) Q^T with known s: U and V are rotations, U diag(s) V^T = F, the
    eigenvalues are those of the sorted s, and the Hessian-vector product equals the
    reference's, whatever basis the kernel picks inside a repeated singular value."""
    sig = torch.tensor(SPECIAL[case], dtype=torch.float64)
    x, tets, ri, f = _tets_with_singular_values(sig, seed=len(case), dtype=dtype,
                                                reflect=reflect)
    w = 0.5 + torch.arange(len(sig), dtype=torch.float64) / 4
    x, tets, ri, wd = x.to(device), tets.to(device), ri.to(device), w.to(dtype).to(device)
    for clamp in (True, False):
        u, rv, ls, la = (t.cpu().double() for t in C.sd_hessian_frames(x, tets, ri, wd, clamp))
        v = torch.linalg.inv(ri.cpu().double()) @ rv
        eye = torch.eye(3, dtype=torch.float64).expand_as(u)
        tol = 1e-12 if dtype == torch.float64 else 2e-6
        torch.testing.assert_close(u.transpose(1, 2) @ u, eye, rtol=0, atol=tol)
        torch.testing.assert_close(v.transpose(1, 2) @ v, eye, rtol=0, atol=50 * tol)
        assert (torch.linalg.det(u) > 0).all() and (torch.linalg.det(v) > 0).all()
        s_sorted = sig.sort(1, descending=True).values
        fk = jacobians(x.cpu().double(), tets.cpu(), ri.cpu().double())
        rec = u @ torch.diag_embed(s_sorted) @ v.transpose(1, 2)
        torch.testing.assert_close(rec, fk, rtol=0, atol=(1e-12 if dtype == torch.float64
                                                          else 1e-5) * 3)
        els, ela = _expected_eigenvalues(s_sorted, w, clamp)
        # s_i is accurate to about eps s_0 / s_i, s_i^-4 to four times that.
        cond = float((s_sorted[:, 0] / s_sorted[:, 2]).max())
        ertol = 16 * torch.finfo(dtype).eps * cond + 1e-12
        torch.testing.assert_close(ls, els, rtol=ertol, atol=0)
        torch.testing.assert_close(la, ela, rtol=ertol, atol=ertol * float(els.abs().max()))
        got = C.sd_hessian_frames(x, tets, ri, wd, clamp)
        exp = _frames_ref(x, tets, ri, wd, clamp)
        _assert_field_close(_hvp(got, x, tets), _hvp(exp, x, tets), ertol, "H v")
    if case == "identity":              # hand-computed: every scaling and flip 8 w, twists 0
        torch.testing.assert_close(ls, 8 * w[:, None, None].expand(-1, 3, 3), rtol=1e-6,
                                   atol=0)
        assert (la.abs() <= 1e-6).all()


@pytest.mark.parametrize("device", DEVICES)
def test_sd_hessian_frames_inverted_tet_returns_negative_last_singular_value(device):
    """Documented for inverted tets (never evaluated by the solver): U, V rotations,
    F = U diag(s) V^T with s = (s0, s1, -|s2|), eigenvalue formulas at that s."""
    sig = torch.tensor([[1.5, 1.0, 0.5], [2.0, 0.8, 0.3]], dtype=torch.float64)
    x, tets, ri, f = _tets_with_singular_values(sig, seed=3)
    x = x.reshape(2, 4, 3)
    x[:, 3] = 2 * x[:, :3].mean(1) - x[:, 3]          # apex through the base: det F < 0
    x = x.reshape(-1, 3)
    fk = jacobians(x, tets, ri)
    assert (torch.linalg.det(fk) < 0).all()
    w = torch.ones(2, dtype=torch.float64)
    u, rv, ls, la = (t.cpu() for t in C.sd_hessian_frames(x.to(device), tets.to(device),
                                                           ri.to(device), w.to(device), True))
    v = torch.linalg.inv(ri) @ rv
    assert (torch.linalg.det(u) > 0).all() and (torch.linalg.det(v) > 0).all()
    s = torch.linalg.svdvals(fk)
    s[:, 2] = -s[:, 2]
    torch.testing.assert_close(u @ torch.diag_embed(s) @ v.transpose(1, 2), fk, rtol=0,
                               atol=1e-12)
    els, ela = _expected_eigenvalues(s, w)
    torch.testing.assert_close(ls, els, rtol=1e-10, atol=0)
    torch.testing.assert_close(la, ela, rtol=1e-10, atol=1e-12)
    assert (ls[:, 1, 2] < 0).any() or (ls[:, 0, 2] < 0).any()      # not PSD there
    exp = _frames_ref(x, tets, ri, w)
    for a, b in zip((u, rv, ls, la), exp):
        torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("dtype", DTYPES)
def test_sd_hessian_frames_empty_and_non_contiguous(dtype, device):
    x, tets, ri = make_case("grid", dtype, device)
    w = torch.rand(tets.shape[0], dtype=dtype, device=device)
    for n in (0, 5):
        out = C.sd_hessian_frames(x[:n], tets[:0], ri[:0], w[:0], True)
        assert all(t.shape == (0, 3, 3) and t.dtype == dtype for t in out)
    xt = x.t().contiguous().t()
    big = torch.zeros(2 * tets.shape[0], 4, dtype=torch.int64, device=device)
    big[::2] = tets
    ri_t = ri.transpose(1, 2).contiguous().transpose(1, 2)
    wt = torch.stack([w, w], 1)[:, 0]
    assert not (xt.is_contiguous() or big[::2].is_contiguous() or ri_t.is_contiguous()
                or wt.is_contiguous())
    for a, b in zip(C.sd_hessian_frames(xt, big[::2], ri_t, wt, True),
                    C.sd_hessian_frames(x, tets, ri, w, True)):
        assert torch.equal(a, b)


def test_sd_hessian_frames_bad_arguments_raise():
    x, tets, ri = make_case("grid", torch.float64, "cpu")
    w = torch.rand(tets.shape[0], dtype=torch.float64)
    bad = tets.clone()
    bad[3, 1] = x.shape[0]
    with pytest.raises(RuntimeError, match="outside"):
        C.sd_hessian_frames(x, bad, ri, w, True)
    with pytest.raises(RuntimeError, match="weights must be"):
        C.sd_hessian_frames(x, tets, ri, w[:-1], True)
    with pytest.raises(RuntimeError, match="dtype"):
        C.sd_hessian_frames(x, tets, ri, w.float(), True)
