"""Side labelling and the half height against the phantoms' geometric truth."""
import numpy as np
import pytest

from torch_flatten.mesh import TetMesh
from torch_flatten.phantoms import curved_slab_mesh
from torch_flatten.sides import label_sides
from torch_flatten.template import FETAL, MATERNAL, RIM, half_height_from_mesh


@pytest.mark.parametrize("shape,radius", [("bowl", 60.0), ("bowl", 150.0), ("wrap", 60.0)])
def test_sides_match_truth(shape, radius):
    v, t, truth = curved_slab_mesh(shape=shape, radius=radius)
    mesh = TetMesh(v, t)
    labels, info = label_sides(mesh, rim_width=9.0)
    side = (labels == FETAL) | (labels == MATERNAL)
    assert side.sum() > 0.4 * (labels > 0).sum()
    acc = (labels[side] == truth["labels"][side]).mean()
    assert acc >= 0.95
    # The rim covers the side wall.
    wall = truth["labels"] == 3
    assert (labels[wall] == RIM).mean() > 0.9


def test_half_height_close_to_truth():
    v, t, truth = curved_slab_mesh(shape="bowl", radius=100.0, spacing=4.0, layers=4)
    mesh = TetMesh(v, t)
    h = half_height_from_mesh(mesh.verts, mesh.tets, mesh.boundary_faces)
    assert abs(h - truth["h"]) < 0.15 * truth["h"]


@pytest.mark.parametrize("shape", ["wrap", "fold"])
def test_constant_thickness_sides_not_swapped(shape):
    # Cylinder-like maternal sides defeat a hull-vertex count (qhull keeps only the ends
    # of the rulings); the hull-area vote must still call the convex side maternal.
    from torch_flatten.phantoms import make_phantom, phantom_mesh
    ph = make_phantom(shape, seed=1, t_center=11.0, t_rim=11.0, thick_offset=(0.0, 0.0))
    v, t, truth = phantom_mesh(ph, spacing=6.0, layers=2)
    mesh = TetMesh(v, t)
    labels, info = label_sides(mesh, rim_width=15.0)
    tl = truth["labels"][mesh.vertex_map >= 0]
    side = (labels == FETAL) | (labels == MATERNAL)
    assert (labels[side] == tl[side]).mean() >= 0.95
    assert info["hull_area_share"][0] > 0.8          # maternal holds most hull area


def test_side_vote_margin_flags_flat_disc_as_ambiguous():
    # A flat disc lies wholly on its hull on both sides: the vote is a tie and says so;
    # a bowl's vote is decisive.
    from torch_flatten.sides import SIDE_MARGIN
    flat = TetMesh(*curved_slab_mesh(shape="flat")[:2])
    _, info = label_sides(flat, rim_width=9.0)
    assert info["ambiguous"] and abs(info["side_margin"]) < SIDE_MARGIN
    np.testing.assert_allclose(sum(info["hull_area_share"]), 1.0)
    bowl = TetMesh(*curved_slab_mesh(shape="bowl", radius=60.0)[:2])
    _, info = label_sides(bowl, rim_width=9.0)
    assert not info["ambiguous"] and info["side_margin"] > 0.5
    np.testing.assert_allclose(info["side_margin"],
                               info["hull_area_share"][0] - info["hull_area_share"][1])


def test_swap_sides_exchanges_fetal_and_maternal_only():
    from torch_flatten.sides import swap_sides
    from torch_flatten.template import INTERIOR
    lab = np.array([INTERIOR, FETAL, MATERNAL, RIM, FETAL, MATERNAL])
    out = swap_sides(lab)
    np.testing.assert_array_equal(out, [INTERIOR, MATERNAL, FETAL, RIM, MATERNAL, FETAL])
    np.testing.assert_array_equal(swap_sides(out), lab)
    np.testing.assert_array_equal(lab, [INTERIOR, FETAL, MATERNAL, RIM, FETAL, MATERNAL])


def test_absorb_small_islands_moves_only_stray_pieces_into_the_rim():
    import scipy.sparse as sp
    from torch_flatten.sides import absorb_small_islands
    # A chain of 12 boundary vertices: side A = 0-4 and 10, side B = 5-9 and 11; no rim.
    n = 12
    i = np.arange(n - 1)
    adj = sp.coo_matrix((np.ones(n - 1), (i, i + 1)), shape=(n, n)).tocsr()
    adj = adj + adj.T
    side = np.zeros(n, bool)
    side[[0, 1, 2, 3, 4, 10]] = True
    areas = np.ones(n)
    rim, moved = absorb_small_islands(adj, np.zeros(n, bool), side, areas, share=0.5)
    # A's piece {10} and B's piece {11} are 1/5 of their sides' main pieces: moved.
    np.testing.assert_array_equal(np.flatnonzero(rim), [10, 11])
    assert moved == 2
    # A large second piece is a real second lobe: kept (the caller widens the rim).
    areas[10] = 4.0
    rim, moved = absorb_small_islands(adj, np.zeros(n, bool), side, areas, share=0.5)
    np.testing.assert_array_equal(np.flatnonzero(rim), [11])
    # Vertices already in the rim stay there; a connected side moves nothing.
    rim0 = np.zeros(n, bool)
    rim0[[9, 10, 11]] = True
    rim, moved = absorb_small_islands(adj, rim0, side, areas, share=0.5)
    np.testing.assert_array_equal(rim, rim0)
    assert moved == 0


def test_spectral_split_of_a_sharp_edged_slab_matches_dense_eigenvector():
    """A thin flat slab with sharp edges: its two faces are nearly disconnected in the
    normal-affinity graph, so the 2nd eigenvalue of L lies within 1e-5 of the 1st.  The
    split must still be the 2nd eigenvector's (compared with a dense eigendecomposition)
    and separate the faces; ARPACK asked for the top two of S returned the 3rd here."""
    import scipy.sparse as sp

    from torch_flatten.phantoms import make_phantom, phantom_mesh
    from torch_flatten.sides import boundary_adjacency, spectral_bipartition

    ph = make_phantom("flat", seed=3, scale=0.4, offcentre=False)
    v, t, truth = phantom_mesh(ph, spacing=4.0, layers=2)
    mesh = TetMesh(v, t)
    bv = np.unique(mesh.boundary_faces)
    local = np.full(mesh.n_verts, -1)
    local[bv] = np.arange(len(bv))
    normals = mesh.boundary_vertex_normals()[bv]
    adj = boundary_adjacency(local[mesh.boundary_faces], len(bv))
    split = spectral_bipartition(normals, adj, gamma=20.0, ring=3)
    # Dense reference: W over 3-ring pairs, L = I - D^-1/2 W D^-1/2.
    m = len(bv)
    step = (adj != 0).astype(float) + sp.identity(m)
    reach = (step @ step @ step).toarray() > 0
    np.fill_diagonal(reach, False)
    w = np.where(reach, np.exp(20.0 * (normals @ normals.T - 1.0)), 0.0)
    d = w.sum(1)
    lap = np.eye(m) - w / np.sqrt(np.outer(d, d))
    vals, vecs = np.linalg.eigh(lap)
    assert vals[1] < 1e-4 < vals[2]                  # the near-degenerate case
    ref = vecs[:, 1] / np.sqrt(d) > 0
    assert min((split != ref).sum(), (split == ref).sum()) == 0
    top, bottom = truth["labels"][bv] == 1, truth["labels"][bv] == 2
    assert ((split[top].all() and not split[bottom].any())      # one face per cluster
            or (split[bottom].all() and not split[top].any()))
    labels, info = label_sides(mesh, rim_width=15.0)  # used to widen the rim until it failed
    side = (labels == FETAL) | (labels == MATERNAL)
    assert info["rim_width"] <= 15.0 and side.sum() > 100   # never widened
    agree = (labels[side] == truth["labels"][side]).mean()
    assert max(agree, 1.0 - agree) == 1.0             # flat: either way up, never mixed


def test_a_rim_too_wide_for_the_placenta_is_narrowed_and_the_sides_stay_right():
    # A 9 mm rim suits this bowl; 60 mm would cover the whole boundary.  Narrowed, the
    # band holds NARROW_RIM_SHARE of the boundary area and the sides keep the truth.
    from torch_flatten.sides import NARROW_RIM_SHARE

    v, t, truth = curved_slab_mesh(shape="bowl", radius=60.0)
    mesh = TetMesh(v, t)
    labels, info = label_sides(mesh, rim_width=60.0)
    assert info["rim_narrowed"] and info["rim_width"] < 60.0
    assert abs(info["rim_share"] - NARROW_RIM_SHARE) < 0.08
    side = (labels == FETAL) | (labels == MATERNAL)
    assert (labels[side] == truth["labels"][side]).mean() >= 0.95
    normal, info9 = label_sides(mesh, rim_width=9.0)
    assert not info9["rim_narrowed"] and info9["rim_width"] == 9.0


def test_a_side_wholly_cut_by_the_field_of_view_is_a_side_label_error():
    # Forcing one whole side (and the wall) into the rim, as a field-of-view cut through
    # it would, leaves one side only: refused with the cut share, never labelled.
    from torch_flatten.errors import MeshError, SideLabelError

    v, t, truth = curved_slab_mesh(shape="bowl", radius=60.0)
    mesh = TetMesh(v, t)
    forced = truth["labels"][:mesh.n_verts] != MATERNAL
    forced &= truth["labels"][:mesh.n_verts] > 0
    with pytest.raises(SideLabelError, match="field of view") as err:
        label_sides(mesh, rim_width=9.0, forced_rim=forced)
    assert isinstance(err.value, MeshError) and 0.3 < err.value.cut_share < 0.8
