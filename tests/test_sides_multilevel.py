"""The multilevel eigenvector path of the side labelling against ARPACK's, on small
phantoms with the size threshold lowered."""
import numpy as np
import pytest

from torch_flatten import sides as S
from torch_flatten.mesh import TetMesh
from torch_flatten.phantoms import make_family, make_phantom, phantom_mesh
from torch_flatten.template import FETAL, MATERNAL


def _case(kind, name, spacing=4.0):
    ph = make_phantom(name, seed=0) if kind == "shape" else make_family(name, 0)
    v, t, truth = phantom_mesh(ph, spacing=spacing, layers=2)
    mesh = TetMesh(v, t)
    return mesh, truth["labels"][mesh.vertex_map >= 0]


def _boundary(mesh):
    faces = mesh.boundary_faces
    bv = np.unique(faces)
    local = np.full(mesh.n_verts, -1)
    local[bv] = np.arange(len(bv))
    adj = S.boundary_adjacency(local[faces], len(bv))
    return mesh.boundary_vertex_normals()[bv], adj


def _sign_agreement(a, b):
    same = (np.sign(a) == np.sign(b)).mean()
    return max(same, 1.0 - same)                      # an eigenvector's sign is free


@pytest.fixture
def counted(monkeypatch):
    """Counts the multilevel calls that returned vectors (not the ARPACK fallback)."""
    used = []
    orig = S._multilevel_vectors

    def wrapped(*args):
        out = orig(*args)
        used.append(out is not None)
        return out

    monkeypatch.setattr(S, "_multilevel_vectors", wrapped)
    return used


@pytest.mark.parametrize("kind,name", [("shape", "bowl"), ("shape", "saddle"),
                                       ("family", "bilobed"), ("family", "spur")])
def test_multilevel_labels_match_arpack_and_truth(kind, name, monkeypatch, counted):
    mesh, truth = _case(kind, name)
    ref, _ = S.label_sides(mesh, rim_width=12.0)
    assert not counted                                # below the threshold: ARPACK only
    monkeypatch.setattr(S, "MULTILEVEL_MIN_VERTS", 0)
    lab, _ = S.label_sides(mesh, rim_width=12.0)
    assert counted and all(counted)                   # the multilevel vectors were used
    bd = ref > 0
    assert (lab[bd] == ref[bd]).mean() >= 0.999
    side = np.isin(truth, (FETAL, MATERNAL))

    def acc(x):
        s = side & np.isin(x, (FETAL, MATERNAL))
        return (x[s] == truth[s]).mean()

    assert acc(lab) >= acc(ref) - 1e-3
    assert acc(lab) >= 0.95


def test_multilevel_vectors_are_arpacks_eigenvectors():
    mesh, _ = _case("shape", "wrap")
    normals, adj = _boundary(mesh)
    ml = S._multilevel_vectors(normals, adj, 20.0, 3, 3)
    assert ml is not None
    arpack = S.spectral_vectors(normals, adj, 20.0, 3, k=3)   # below the threshold
    s, dinv, _ = S._normalised_affinity(normals, adj, 20.0, 3)
    for j in range(3):
        # The residual on S of y = D^1/2 x, the quantity ARPACK stops at.
        y = ml[:, j] / dinv
        y /= np.linalg.norm(y)
        mu = y @ (s @ y)
        assert np.linalg.norm(s @ y - mu * y) <= 1.01 * S.SPECTRAL_TOL
        ya = arpack[:, j] / dinv
        ya /= np.linalg.norm(ya)
        assert abs(mu - ya @ (s @ ya)) < 1e-9
        assert _sign_agreement(ml[:, j], arpack[:, j]) >= 0.999
    # Deterministic: bitwise the same on a second run.
    np.testing.assert_array_equal(ml, S._multilevel_vectors(normals, adj, 20.0, 3, 3))


def test_multilevel_falls_back_to_arpack_when_not_converged(monkeypatch):
    mesh, _ = _case("shape", "fold", spacing=6.0)
    normals, adj = _boundary(mesh)
    arpack = S.spectral_vectors(normals, adj, 20.0, 3, k=3)
    monkeypatch.setattr(S, "MULTILEVEL_MAXITER", 1)
    assert S._multilevel_vectors(normals, adj, 20.0, 3, 3) is None
    monkeypatch.setattr(S, "MULTILEVEL_MIN_VERTS", 0)
    np.testing.assert_array_equal(S.spectral_vectors(normals, adj, 20.0, 3, k=3), arpack)
