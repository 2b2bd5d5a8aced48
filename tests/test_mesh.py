"""TetMesh: validation errors, orientation, boundary, areas and volumes."""
import numpy as np
import pytest
import torch

from torch_flatten.mesh import MeshError, TetMesh

UNIT = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1.0]])


def cube_mesh(n=2, size=1.0):
    from torch_flatten.phantoms import curved_slab_mesh  # noqa: F401  (Kuhn split below)
    from torch_flatten.phantoms import _KUHN, _CORNER
    g = np.stack(np.meshgrid(*[np.arange(n + 1)] * 3, indexing="ij"), -1).reshape(-1, 3) * size / n
    idx = np.arange((n + 1) ** 3).reshape(n + 1, n + 1, n + 1)
    cells = []
    for i in range(n):
        for j in range(n):
            for k in range(n):
                cells.append([idx[i + a, j + b, k + c] for a, b, c in _CORNER])
    tets = np.array(cells)[:, _KUHN].reshape(-1, 4)
    # Kuhn tets alternate in handedness: orient each (an untangled grid we built).
    neg = np.linalg.det(g[tets[:, 1:]] - g[tets[:, :1]]) < 0
    tets[neg, 2], tets[neg, 3] = tets[neg, 3].copy(), tets[neg, 2].copy()
    return g, tets


def test_orientation_and_volumes():
    tets = np.array([[0, 2, 1, 3]])               # negatively oriented
    m = TetMesh(UNIT, tets)
    assert m.n_flipped_input == 1 and m.reoriented
    assert np.allclose(m.volumes(), [1 / 6])
    assert not TetMesh(UNIT, np.array([[0, 1, 2, 3]])).reoriented


def test_mirrored_mesh_is_reoriented_as_a_whole():
    v, t = cube_mesh(3, size=2.0)
    m = TetMesh(v * np.array([1.0, 1.0, -1.0]), t)   # a mirroring affine: every tet negative
    assert m.reoriented and m.n_flipped_input == len(t)
    assert np.all(m.volumes() > 0) and np.isclose(m.volumes().sum(), 8.0)
    assert np.isclose(m.boundary_vertex_areas().sum(), 24.0)
    plain = TetMesh(v, t)
    assert not plain.reoriented and plain.n_flipped_input == 0


def test_mixed_orientation_is_refused_with_the_count():
    # A locally tangled mesh: one vertex pushed through a face inverts the tets around it.
    v, t = cube_mesh(3, size=3.0)
    centre = np.flatnonzero(np.all(np.isclose(v, 1.0), axis=1))[0]   # an interior vertex
    v = v.copy()
    v[centre] += [1.6, 0.0, 0.0]
    vol = np.linalg.det(v[t[:, 1:]] - v[t[:, :1]])
    n_neg = int((vol < 0).sum())
    assert 0 < n_neg < len(t) // 2
    with pytest.raises(MeshError, match=rf"disagree in orientation: {n_neg} of {len(t)} .* "
                                        rf"so {n_neg} tets are inverted"):
        TetMesh(v, t)
    # A few tets wound the wrong way (an untangled mesh, inconsistent winding): refused too.
    v, t = cube_mesh(2)
    t = t.copy()
    t[:3, [2, 3]] = t[:3, [3, 2]]
    with pytest.raises(MeshError, match=r"3 tets are inverted relative to the rest \(first tets: \[0, 1, 2\]\)"):
        TetMesh(v, t)


def test_fold_with_positive_tets_is_refused():
    # Two positive tets on the same side of their shared face: both wind it the same way.
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0.2, 0.2, 1], [0.3, 0.3, 2.0]])
    with pytest.raises(MeshError, match="1 interior faces are wound the same way.*folds"):
        TetMesh(v, np.array([[0, 1, 2, 3], [0, 1, 2, 4]]))
    below = v.copy()
    below[4] = [0.3, 0.3, -1.0]                      # one on each side: a valid mesh
    m = TetMesh(below, np.array([[0, 1, 2, 3], [0, 2, 1, 4]]))
    assert len(m.boundary_faces) == 6


def test_face_shared_by_three_tets_is_refused():
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0.2, 0.2, 1], [0.2, 0.2, -1], [0.3, 0.3, 2.0]])
    with pytest.raises(MeshError, match="shared by more than two tets"):
        TetMesh(v, np.array([[0, 1, 2, 3], [0, 2, 1, 4], [0, 1, 2, 5]]))


def test_cube_boundary_area_normals_volume():
    v, t = cube_mesh(3, size=2.0)
    m = TetMesh(v, t)
    assert np.isclose(m.volumes().sum(), 8.0)
    assert np.isclose(m.boundary_vertex_areas().sum(), 24.0)
    assert np.isclose(m.normalized_boundary_areas().sum(), 1.0)
    assert np.isclose(m.normalized_volumes().sum(), 1.0)
    # Outward normals: point away from the cube centre on every boundary vertex.
    bv = m.boundary_vertices
    n = m.boundary_vertex_normals()[bv]
    assert np.all(np.einsum("ij,ij->i", n, m.verts[bv] - 1.0) > 0)
    # Interior vertices are not on the boundary.
    assert len(bv) == 4 ** 3 - 2 ** 3


def test_unused_vertices_dropped_with_map():
    v = np.vstack([UNIT, [[5, 5, 5]]])
    v = np.vstack([[[9, 9, 9]], v])               # unused vertex first
    m = TetMesh(v, np.array([[1, 2, 3, 4]]))
    assert m.n_unused == 2 and m.n_verts == 4
    assert m.vertex_map.tolist() == [-1, 0, 1, 2, 3, -1]


def test_torch_input_and_float32():
    m = TetMesh(torch.tensor(UNIT), torch.tensor([[0, 1, 2, 3]]), dtype=torch.float32)
    assert m.rest_inverse().dtype == torch.float32
    assert torch.allclose(m.rest_inverse()[0], torch.eye(3))


@pytest.mark.parametrize("verts,tets,match", [
    (np.array([[0, 0, np.nan], [1, 0, 0], [0, 1, 0], [0, 0, 1]]), [[0, 1, 2, 3]], "NaN"),
    (UNIT, [[0, 1, 2, 7]], "outside"),
    (UNIT, [[0, 1, 2, -1]], "outside"),
    (np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0.0]]), [[0, 1, 2, 3]], "degenerate"),
    (UNIT, [[0, 1, 2, 2]], "repeat"),
    (np.zeros((0, 3)), np.zeros((0, 4), int), "empty"),
    (UNIT, [[0, 1, 2]], r"\(K, 4\)"),
    (UNIT[:, :2], [[0, 1, 2, 3]], r"\(N, 3\)"),
    (UNIT, [[0.5, 1, 2, 3]], "integer"),
])
def test_bad_input_errors(verts, tets, match):
    with pytest.raises(MeshError, match=match):
        TetMesh(verts, np.asarray(tets))


def test_two_pieces_rejected():
    v = np.vstack([UNIT, UNIT + 10])
    with pytest.raises(MeshError, match="2 disconnected pieces"):
        TetMesh(v, np.array([[0, 1, 2, 3], [4, 5, 6, 7]]))
    assert TetMesh(v, np.array([[0, 1, 2, 3], [4, 5, 6, 7]]), allow_disconnected=True).n_tets == 2


def test_degenerate_error_names_tets():
    v, t = cube_mesh(2)
    t = np.vstack([t, [[0, 9, 3, 12]]])           # four coplanar vertices of the z = 0 face
    with pytest.raises(MeshError, match=r"1 degenerate tets .*\[%d\]" % (len(t) - 1)):
        TetMesh(v, t)


def test_mesh_is_read_only_and_its_caches_cannot_be_corrupted():
    v, t = cube_mesh(3)
    m = TetMesh(v, t)
    assert v.flags.writeable and t.flags.writeable            # the inputs stay writable
    with pytest.raises(ValueError):
        m.verts[0, 0] = 5.0
    with pytest.raises(ValueError):
        m.tets[0, 0] = 1
    with pytest.raises(AttributeError, match="build a new TetMesh"):
        m.verts = v
    with pytest.raises(ValueError):
        m.boundary_faces[0, 0] = 0
    vol = m.volumes()
    vol[:] = -1.0                                             # a copy: the cache stays
    assert np.all(m.volumes() > 0) and np.isclose(m.volumes().sum(), 1.0)
    areas = m.boundary_vertex_areas()
    areas[:] = 0.0
    assert np.isclose(m.boundary_vertex_areas().sum(), 6.0)
    cent = m.tet_centroids()
    cent[:] = 0.0
    assert np.allclose(m.tet_centroids(), v[t].mean(1))


def test_cached_geometry_equals_plain_references():
    v, t = cube_mesh(3, size=2.0)
    v = v + 0.03 * np.sin(5.0 * v[:, [1, 2, 0]])
    m = TetMesh(v, t)
    # Boundary faces: the faces whose sorted vertex triple occurs once, in tet order.
    faces = m.tets[:, [[1, 2, 3], [0, 3, 2], [0, 1, 3], [0, 2, 1]]].reshape(-1, 3)
    _, inv, cnt = np.unique(np.sort(faces, axis=1), axis=0, return_inverse=True,
                            return_counts=True)
    bf = faces[cnt[inv.ravel()] == 1]
    assert np.array_equal(m.boundary_faces, bf)
    assert np.array_equal(m.boundary_vertices, np.unique(bf))
    # Areas and normals: np.add.at in face order gives the same sums, bit for bit.
    cr = np.cross(v[bf[:, 1]] - v[bf[:, 0]], v[bf[:, 2]] - v[bf[:, 0]])
    a = 0.5 * np.linalg.norm(cr, axis=1)
    ref = np.zeros(len(v))
    np.add.at(ref, bf.ravel(), np.repeat(a / 3.0, 3))
    assert np.array_equal(m.boundary_vertex_areas(), ref)
    n = np.zeros((len(v), 3))
    for c in range(3):
        np.add.at(n, bf[:, c], cr / np.linalg.norm(cr, axis=1)[:, None] * a[:, None])
    norm = np.linalg.norm(n, axis=1, keepdims=True)
    n = np.where(norm > 0, n / np.maximum(norm, 1e-300), 0.0)
    assert np.array_equal(m.boundary_vertex_normals(), n)
    assert np.allclose(m.volumes(), np.linalg.det(v[t[:, 1:]] - v[t[:, :1]]) / 6.0,
                       rtol=1e-13)
    assert np.allclose(m.tet_centroids(), v[t].mean(1), rtol=0, atol=1e-15)


def _half_height_reference(verts, tets, faces, percentile=95.0):
    """Every tet, every sample (edge midpoints twice, once per face), LAPACK volumes."""
    from scipy.spatial import cKDTree
    tri = verts[faces]
    samples = np.concatenate([verts[np.unique(faces)], tri.mean(1),
                              0.5 * (tri[:, 0] + tri[:, 1]), 0.5 * (tri[:, 1] + tri[:, 2]),
                              0.5 * (tri[:, 2] + tri[:, 0])])
    dist, _ = cKDTree(samples).query(verts[tets].mean(1))
    vol = np.abs(np.linalg.det(verts[tets[:, 1:]] - verts[tets[:, :1]])) / 6.0
    order = np.argsort(dist)
    cdf = np.cumsum(vol[order]) / vol.sum()
    return float(dist[order][min(np.searchsorted(cdf, percentile / 100.0), len(dist) - 1)])


def test_half_height_exact_below_the_sample_size_and_sampled_above():
    from torch_flatten.phantoms import curved_slab_mesh
    from torch_flatten.template import half_height_from_mesh
    v, t, truth = curved_slab_mesh(shape="bowl", radius=100.0, spacing=3.0, layers=6)
    m = TetMesh(v, t)
    args = m.verts, m.tets, m.boundary_faces
    full = half_height_from_mesh(*args)
    assert len(m.tets) <= 50_000                      # below DEPTH_SAMPLES: every tet
    # Deduplicated samples give the same nearest distances: the same h.
    assert full == _half_height_reference(*args)
    assert full == half_height_from_mesh(*args, volumes=m.volumes(),
                                         centroids=m.tet_centroids())
    # Above the threshold (lowered here): a volume-proportional sample of the tets.
    for n in (len(m.tets) // 4, len(m.tets) // 10):
        h = half_height_from_mesh(*args, max_samples=n)
        assert h == half_height_from_mesh(*args, max_samples=n)      # deterministic
        assert h != full and abs(h / full - 1) < 0.01
    assert abs(full - truth["h"]) < 0.15 * truth["h"]
