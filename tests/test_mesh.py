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
    return g, tets


def test_orientation_and_volumes():
    tets = np.array([[0, 2, 1, 3]])               # negatively oriented
    m = TetMesh(UNIT, tets)
    assert m.n_flipped_input == 1
    assert np.allclose(m.volumes(), [1 / 6])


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
