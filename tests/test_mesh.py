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
