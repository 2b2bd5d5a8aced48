"""Closed-form 3x3 algebra (torch_flatten.mat3) and the fast rest-shape paths built on it:
the rest Laplacian, map metrics and weighted percentiles, against LAPACK / plain references."""
import numpy as np
import pytest
import scipy.sparse as sp
import torch

from torch_flatten.errors import ArgumentError
from torch_flatten.mat3 import det3, det3_parts, inv3, inv3_parts, matmul3_parts


def _random(n, seed=0, dtype=np.float64):
    return np.random.default_rng(seed).standard_normal((n, 3, 3)).astype(dtype)


def _near_singular(n, seed=1, scale=1e-9):
    """Rank-2 matrices plus a ``scale`` perturbation (condition numbers ~1/scale)."""
    rng = np.random.default_rng(seed)
    u = rng.standard_normal((n, 3, 2))
    v = rng.standard_normal((n, 2, 3))
    return u @ v + scale * rng.standard_normal((n, 3, 3))


def test_hand_computed_values():
    a = np.array([[2.0, 0.0, 0.0], [0.0, 3.0, 0.0], [0.0, 0.0, 4.0]])
    assert det3(a) == 24.0
    assert np.array_equal(inv3(a), np.diag([0.5, 1 / 3, 0.25]))
    b = np.array([[1.0, 2.0, 3.0], [0.0, 1.0, 4.0], [5.0, 6.0, 0.0]])   # det 1
    assert det3(b) == 1.0
    assert np.array_equal(inv3(b), [[-24.0, 18.0, 5.0], [20.0, -15.0, -4.0], [-5.0, 4.0, 1.0]])


@pytest.mark.parametrize("dtype,rtol", [(np.float64, 1e-13), (np.float32, 2e-5)])
def test_random_against_lapack(dtype, rtol):
    a = _random(5000, dtype=dtype)
    ref = np.linalg.det(a.astype(np.float64))
    scale = np.prod(np.linalg.norm(a.astype(np.float64), axis=2), axis=1)   # |a1||a2||a3|
    d = det3(a)
    assert d.dtype == dtype
    assert np.all(np.abs(d - ref) <= rtol * scale)
    inv, d2 = inv3(a, return_det=True)
    assert inv.dtype == dtype and inv.flags.c_contiguous
    assert np.array_equal(d2, d)
    cond = np.linalg.cond(a.astype(np.float64))
    ref_inv = np.linalg.inv(a.astype(np.float64))
    err = np.abs(inv - ref_inv).max((1, 2)) / np.abs(ref_inv).max((1, 2))
    assert np.all(err <= 20 * rtol * cond)


def test_near_degenerate_against_lapack():
    a = _near_singular(2000)
    scale = np.prod(np.linalg.norm(a, axis=2), axis=1)
    # Both are backward stable: the determinants agree to eps times the row-norm product,
    # far below the size of the determinants themselves (~1e-9 here).
    assert np.all(np.abs(det3(a) - np.linalg.det(a)) <= 1e-14 * scale)
    inv = inv3(a)
    cond = np.linalg.cond(a)
    assert cond.min() > 1e6
    ref_inv = np.linalg.inv(a)
    err = np.abs(inv - ref_inv).max((1, 2)) / np.abs(ref_inv).max((1, 2))
    assert np.all(err <= 1e-14 * cond)
    # Residual of the inverse: relative to cond, as LAPACK's.
    res = np.abs(inv @ a - np.eye(3)).max((1, 2))
    assert np.all(res <= 1e-13 * cond)


def test_singular_gives_inf_not_an_error():
    a = np.array([[[1.0, 2.0, 3.0], [2.0, 4.0, 6.0], [0.0, 1.0, 1.0]]])
    inv, d = inv3(a, return_det=True)
    assert d[0] == 0.0
    assert not np.isfinite(inv).all()


def test_empty_noncontiguous_batched_and_integer_inputs():
    assert det3(np.zeros((0, 3, 3))).shape == (0,)
    assert inv3(np.zeros((0, 3, 3))).shape == (0, 3, 3)
    inv, d = inv3(np.zeros((0, 3, 3)), return_det=True)
    assert inv.shape == (0, 3, 3) and d.shape == (0,)
    a = _random(40, seed=3)
    view = a.transpose(0, 2, 1)[::2]                  # non-contiguous
    assert not view.flags.c_contiguous
    assert np.allclose(det3(view), np.linalg.det(view), rtol=0, atol=1e-12)
    assert np.allclose(inv3(view), np.linalg.inv(view), rtol=1e-10, atol=1e-10)
    batch = a.reshape(4, 10, 3, 3)
    assert det3(batch).shape == (4, 10) and inv3(batch).shape == (4, 10, 3, 3)
    assert np.array_equal(det3(batch).ravel(), det3(a))
    ints = np.array([[[2, 1, 0], [0, 1, 0], [1, 0, 1]]])
    assert det3(ints).dtype == np.float64 and det3(ints)[0] == 2.0
    with pytest.raises(ArgumentError, match="a"):
        det3(np.zeros((4, 3)))
    with pytest.raises(ArgumentError, match="a"):
        inv3(np.zeros((2, 2, 2)))


def test_parts_layout_equals_the_stacked_api():
    a = _random(300, seed=4)
    parts = np.ascontiguousarray(a.transpose(1, 2, 0))        # (3, 3, K)
    assert np.array_equal(det3_parts(parts), det3(a))
    inv, d = inv3_parts(parts)
    assert np.array_equal(inv.transpose(2, 0, 1), inv3(a))
    assert np.array_equal(d, det3(a))
    b = _random(300, seed=5)
    prod = matmul3_parts(parts, np.ascontiguousarray(b.transpose(1, 2, 0)))
    assert np.allclose(prod.transpose(2, 0, 1), a @ b, rtol=1e-14, atol=1e-13)


# ---- users of the closed form --------------------------------------------------------
def _slab():
    """A small curved slab, positively oriented (vertices, tets)."""
    from torch_flatten.mesh import TetMesh
    from torch_flatten.phantoms import curved_slab_mesh
    m = TetMesh(*curved_slab_mesh(spacing=10.0, layers=2)[:2])
    return np.array(m.verts), np.array(m.tets)


def _laplacian_reference(rest_inv, tets, w, n):
    """sum_k w_k G_k G_k^T by batched matmuls and one COO sum (the textbook assembly)."""
    b = np.array([[-1.0, -1.0, -1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
    g = np.matmul(b, rest_inv)
    local = np.matmul(g, g.transpose(0, 2, 1)) * w[:, None, None]
    rows = np.repeat(tets, 4, axis=1).ravel()
    cols = np.tile(tets, (1, 4)).ravel()
    return sp.coo_matrix((local.ravel(), (rows, cols)), shape=(n, n)).tocsr()


def test_rest_laplacian_against_the_textbook_assembly():
    from torch_flatten.energy import rest_laplacian
    v, t = _slab()
    rest_inv = np.linalg.inv((v[t[:, 1:]] - v[t[:, :1]]).transpose(0, 2, 1))
    w = np.random.default_rng(0).random(len(t)) + 0.5
    n = len(v) + 1                                              # one row used by no tet (h)
    got = rest_laplacian(torch.from_numpy(rest_inv), torch.from_numpy(t),
                         torch.from_numpy(w), n)
    ref = _laplacian_reference(rest_inv, t, w, n)
    assert got.has_sorted_indices
    assert np.array_equal(got.indptr, ref.indptr) and np.array_equal(got.indices, ref.indices)
    assert np.allclose(got.data, ref.data, rtol=1e-13, atol=1e-13 * np.abs(ref.data).max())
    assert (got - got.T).nnz == 0                               # exactly symmetric
    # x^T L x = sum_k w_k |grad x|^2 for a linear field x = c . p: |c|^2 sum w.
    c = np.array([0.3, -1.2, 0.7])
    x = np.append(v @ c, 5.0)
    assert np.isclose(x @ (got @ x), (c @ c) * w.sum(), rtol=1e-12)


def test_rest_laplacian_keeps_an_edge_whose_sum_is_zero():
    # A fan of right-angled tets around one axis: some edges sum to exactly zero.  The
    # pattern keeps them (an entry for every tet edge), and the Hessian-weighted Laplacian,
    # which maps each tet edge to its entry of that pattern, stays right.
    from torch_flatten.energy import WeightedLaplacian, rest_laplacian
    ring = 40
    a = np.linspace(0, 2 * np.pi, ring, endpoint=False)
    v = np.concatenate([[[0.0, 0.0, 0.0], [0.0, 0.0, 1.0]],
                        np.stack([np.cos(a), np.sin(a), np.zeros(ring)], 1)])
    i = np.arange(ring)
    t = np.stack([np.zeros(ring, int), 2 + i, 2 + (i + 1) % ring, np.ones(ring, int)], 1)
    t = t[np.random.default_rng(1).permutation(ring)]
    rest_inv = np.linalg.inv((v[t[:, 1:]] - v[t[:, :1]]).transpose(0, 2, 1))
    ri, tt = torch.from_numpy(rest_inv), torch.from_numpy(t)
    for seed in (0, 1):
        w = np.random.default_rng(seed).random(len(t)) + 0.5
        ref = _laplacian_reference(rest_inv, t, w, len(v))
        assert (ref.data == 0).any()
        for got in (rest_laplacian(ri, tt, torch.from_numpy(w), len(v)),
                    WeightedLaplacian(ri, tt, len(v))(torch.from_numpy(w))):
            assert np.array_equal(got.indptr, ref.indptr)
            assert np.array_equal(got.indices, ref.indices)
            np.testing.assert_allclose(got.data, ref.data, rtol=1e-13,
                                       atol=1e-14 * np.abs(ref.data).max())


def test_weighted_percentile_equals_a_full_sort():
    from torch_flatten.metrics import _weighted_percentile

    def full(values, w, q):
        order = np.argsort(values, kind="stable")
        cdf = np.cumsum(w[order])
        return float(values[order][min(np.searchsorted(cdf, q), len(values) - 1)])

    rng = np.random.default_rng(2)
    for trial in range(40):
        n = int(rng.integers(1, 60000))
        values = (rng.standard_normal(n) if trial % 2 else
                  rng.integers(0, 7, n).astype(float))           # many ties
        w = rng.random(n) ** (1 + 6 * (trial % 3))               # very uneven weights
        w /= w.sum()
        for q in (0.01, 0.99):
            assert _weighted_percentile(values, w, q) == full(values, w, q)


def test_map_metrics_against_lapack():
    from torch_flatten.metrics import map_metrics
    v, t = _slab()
    flat = v * np.array([1.5, 0.8, 0.6]) + 0.2 * np.sin(0.1 * v[:, [2, 0, 1]])
    labels = np.zeros(len(v), np.int64)
    metrics, per = map_metrics(v, flat, t, labels, 1.0, 1.0)
    er = (v[t[:, 1:]] - v[t[:, :1]]).transpose(0, 2, 1)
    ef = (flat[t[:, 1:]] - flat[t[:, :1]]).transpose(0, 2, 1)
    j = ef @ np.linalg.inv(er)
    dist = (j ** 2).sum((1, 2)) + (np.linalg.inv(j) ** 2).sum((1, 2))
    assert np.allclose(per["distortion"], dist, rtol=1e-12)
    assert np.allclose(per["log2_detJ"], np.log2(np.linalg.det(j)), rtol=0, atol=1e-12)
    edges = np.array([[0, 1], [0, 2], [0, 3], [1, 2], [1, 3], [2, 3]])
    lr = np.linalg.norm(v[t[:, edges[:, 1]]] - v[t[:, edges[:, 0]]], axis=2)
    lf = np.linalg.norm(flat[t[:, edges[:, 1]]] - flat[t[:, edges[:, 0]]], axis=2)
    assert per["log2_edge_ratio"].shape == (len(t), 6)
    assert np.allclose(per["log2_edge_ratio"], np.log2(lf / lr), rtol=0, atol=1e-12)
    vol = np.abs(np.linalg.det(er)) / 6
    assert np.isclose(metrics["distortion_above_min"],
                      (vol * dist).sum() / vol.sum() / 6 - 1, rtol=1e-12)
    assert metrics["flipped_tets"] == 0
