"""Side labelling on the phantom families (spurs, islands, bilobed, saddles, cuts, ...)
against the phantoms' ground-truth sides, and the image evidence for the side choice.

Meshes come from the cleaned mask: ``torch_flatten.meshing.mesh_mask`` (the pipeline's
lattice mesher) when it imports, else a voxel mesh (Kuhn tets of the mask's voxels,
boundary smoothed), deterministic and about a second on these 3 mm phantoms; the
stability test meshes each phantom both ways.
"""
from __future__ import annotations

import itertools

import numpy as np
import pytest
import scipy.sparse as sp
import scipy.sparse.csgraph as cg

from torch_flatten import phantoms as P
from torch_flatten.mask import preprocess_mask
from torch_flatten.mesh import TetMesh, boundary_faces, tet_signed_volumes
from torch_flatten.sides import (MAX_RIM_SHARE, MIN_SIDE_SHARE, image_side_evidence,
                                 keep_largest_pieces, label_sides, swap_sides)
from torch_flatten.template import FETAL, MATERNAL, RIM

# Rim half width in voxels for the half-size phantoms (~10 x 7.5 cm): the pipeline's
# 5 voxels already cover 40-80 % of their boundary.
RIM_VOXELS = 3.0

# Measured on seeds 0-2 of every family: side accuracy 1.000 everywhere, smallest side
# 0.16 of the boundary area (speckle), largest rim share 0.64 (speckle).
MIN_ACCURACY = 0.98
MIN_SIDE_AFTER_RIM = 0.12


def voxel_mesh(mask, affine, smooth=6):
    """(verts (N, 3) mm, tets (K, 4)) of the cleaned mask: 6 Kuhn tets per voxel, the
    boundary vertices moved halfway to their neighbours' mean ``smooth`` times (a move
    that would leave a tet under 2 % of its voxel volume is undone)."""
    zooms = np.linalg.norm(affine[:3, :3], axis=0)
    mask = np.pad(np.asarray(mask, bool), 2)          # a cut-off organ gets a face
    affine = affine.copy()
    affine[:3, 3] -= affine[:3, :3] @ np.full(3, 2.0)
    mask = preprocess_mask(mask, zooms).mask   # largest piece, holes filled
    shape = np.array(mask.shape) + 1
    vox = np.argwhere(mask)
    corners = np.stack([np.ravel_multi_index((vox + np.array(c)).T, shape)
                        for c in itertools.product((0, 1), repeat=3)], 1)
    used, tets = np.unique(corners[:, P._KUHN].reshape(-1, 4), return_inverse=True)
    tets = tets.reshape(-1, 4)
    verts = (np.stack(np.unravel_index(used, shape), 1) - 0.5) @ affine[:3, :3].T + affine[:3, 3]
    neg = tet_signed_volumes(verts, tets) < 0
    tets[neg, 2], tets[neg, 3] = tets[neg, 3].copy(), tets[neg, 2].copy()
    f = boundary_faces(tets)
    n = len(verts)
    a = sp.coo_matrix((np.ones(3 * len(f)), (f.ravel(), f[:, [1, 2, 0]].ravel())),
                      shape=(n, n)).tocsr()
    a = ((a + a.T) > 0).astype(float)
    deg = np.asarray(a.sum(1)).ravel()
    on = deg > 0
    min_vol = 0.02 * np.prod(zooms) / 6.0
    for _ in range(smooth):
        new = verts.copy()
        new[on] = 0.5 * verts[on] + 0.5 * (a @ verts)[on] / deg[on, None]
        bad = tet_signed_volumes(new, tets) < min_vol
        while bad.any():
            back = np.unique(tets[bad])
            new[back] = verts[back]
            bad = tet_signed_volumes(new, tets) < min_vol
        verts = new
    return verts, tets


def mask_mesh(mask, affine):
    """(verts, tets) of a raw phantom mask: cleaned as the pipeline does (largest piece,
    holes filled; padded, so a cut-off organ gets a face), then meshed."""
    try:
        from torch_flatten.meshing import mesh_mask
    except ImportError:
        return voxel_mesh(mask, affine)
    zooms = np.linalg.norm(affine[:3, :3], axis=0)
    clean = preprocess_mask(np.pad(np.asarray(mask, bool), 2), zooms).mask
    v, t = mesh_mask(clean, _padded(affine))[:2]
    return v, t


def _padded(affine):
    out = affine.copy()
    out[:3, 3] -= affine[:3, :3] @ np.full(3, 2.0)
    return out


def _score(ph, raster, mesh, labels):
    """(accuracy, rim share, artefact share of each side): accuracy over boundary
    vertices labelled fetal/maternal whose truth is fetal/maternal."""
    truth = ph.boundary_truth(mesh.verts, raster)
    bv = np.unique(mesh.boundary_faces)
    area = mesh.boundary_vertex_areas()[bv]
    lab, tr = labels[bv], truth[bv]
    sel = np.isin(lab, (FETAL, MATERNAL)) & np.isin(tr, (1, 2))
    acc = float((lab[sel] == tr[sel]).mean())
    rim = float(area[lab == RIM].sum() / area.sum())
    art = [float(area[(lab == s) & (tr == P.ARTEFACT)].sum() / area[lab == s].sum())
           for s in (FETAL, MATERNAL)]
    return acc, rim, art


def _label_family(family, seed, rim_voxels=RIM_VOXELS, **kw):
    ph = P.make_family(family, seed, **kw)
    r = ph.rasterize()
    mesh = TetMesh(*mask_mesh(r["mask"], r["affine"]))
    rim_width = rim_voxels * float(min(ph.voxel_size))
    labels, info = label_sides(mesh, rim_width=rim_width)
    return ph, r, mesh, labels, info, rim_width


def _check(family, seed):
    ph, r, mesh, labels, info, rim_width = _label_family(family, seed)
    acc, rim, art = _score(ph, r, mesh, labels)
    assert acc >= MIN_ACCURACY, (family, seed, acc, info)
    assert info["split_share"] >= MIN_SIDE_SHARE
    assert min(info["side_area_share"]) >= MIN_SIDE_AFTER_RIM
    np.testing.assert_allclose(info["rim_share"], rim)
    # The rim is widened only while it stays under the cap.
    assert info["rim_width"] == rim_width or rim <= MAX_RIM_SHARE + 1e-9
    # Artefacts never make a side: measured, the bridge's handle is 0.19-0.26 of the fetal
    # side's area (it is attached to it), a spur 0.06, everything else 0.
    assert max(art) < 0.35


@pytest.mark.parametrize("family", ["islands"])
def test_family_sides_quick(family):
    _check(family, 0)


@pytest.mark.slow
@pytest.mark.parametrize("family", P.FAMILIES)
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_family_sides_over_seeds(family, seed):
    _check(family, seed)


@pytest.mark.slow
def test_spur_is_never_a_side():
    # The finger's own vertices must not form a side: every accepted split has two
    # large pieces, and the fetal side carries the spur as a small part at most.
    ph, r, mesh, labels, info, _ = _label_family("spur", 1)
    acc, _, art = _score(ph, r, mesh, labels)
    assert r["artefact"].sum() > 20                   # the finger is in the mask
    # Measured: the finger and its foot are 5.8 % of the fetal side's area.
    assert info["split_share"] > 0.4 and acc >= MIN_ACCURACY and art[0] < 0.1
    truth = ph.boundary_truth(mesh.verts, r)
    on_spur = truth == P.ARTEFACT
    assert on_spur.sum() > 10 and not (labels[on_spur] == MATERNAL).any()


@pytest.mark.slow
def test_bilobed_rim_stays_thin_under_a_wide_rim():
    # The pipeline's 5-voxel rim on a half-size bilobed placenta: the old widening grew it
    # until a side vanished (ValueError); now it is not widened past its start, the
    # stray pieces are moved and reported, and the sides stay right.
    ph, r, mesh, labels, info, rim_width = _label_family("bilobed", 0, rim_voxels=5.0)
    acc, rim, _ = _score(ph, r, mesh, labels)
    assert info["rim_width"] <= rim_width and acc >= MIN_ACCURACY   # never widened
    assert info["n_fetal"] > 0 and info["n_maternal"] > 0
    for side in (FETAL, MATERNAL):                    # each side is one piece
        keep = np.flatnonzero(labels == side)
        adj = mesh_adjacency(mesh)[keep][:, keep]
        assert cg.connected_components(adj, directed=False)[0] == 1


def mesh_adjacency(mesh):
    f = mesh.boundary_faces
    n = mesh.n_verts
    a = sp.coo_matrix((np.ones(3 * len(f)), (f.ravel(), f[:, [1, 2, 0]].ravel())),
                      shape=(n, n)).tocsr()
    return a + a.T


def test_keep_largest_pieces_moves_all_but_the_largest():
    n = 12
    i = np.arange(n - 1)
    adj = sp.coo_matrix((np.ones(n - 1), (i, i + 1)), shape=(n, n)).tocsr()
    adj = adj + adj.T
    side = np.zeros(n, bool)
    side[[0, 1, 2, 3, 4, 10]] = True                  # A: 0-4 and 10; B: 5-9 and 11
    areas = np.ones(n)
    areas[10] = 4.0                                   # a big second piece: still moved
    rim, pieces, moved = keep_largest_pieces(adj, np.zeros(n, bool), side, areas)
    np.testing.assert_array_equal(np.flatnonzero(rim), [10, 11])
    assert (pieces, moved) == (2, 2)


@pytest.mark.slow
@pytest.mark.parametrize("shape,seed", [("saddle", 0), ("saddle", 1), ("bowl", 2)])
def test_side_choice_stable_across_meshings(shape, seed):
    # The same phantom meshed three ways (structured Kuhn mesh; the lattice mesher and the
    # voxel mesh of its mask): every labelling agrees with the truth, hence with the others.
    ph = P.make_phantom(shape, seed=seed, scale=0.5)
    v, t, truth = P.phantom_mesh(ph, spacing=4.0, layers=2)
    kuhn = TetMesh(v, t)
    lab_k, _ = label_sides(kuhn, rim_width=9.0)
    tl = truth["labels"][kuhn.vertex_map >= 0]
    side = np.isin(lab_k, (FETAL, MATERNAL)) & np.isin(tl, (1, 2))
    assert (lab_k[side] == tl[side]).mean() >= MIN_ACCURACY
    r = ph.rasterize()
    for mesher in (mask_mesh, voxel_mesh):
        m = TetMesh(*mesher(r["mask"], r["affine"]))
        lab_m, _ = label_sides(m, rim_width=9.0)
        assert _score(ph, r, m, lab_m)[0] >= MIN_ACCURACY, mesher.__name__


def test_demo_saddle_same_side_on_two_lattices():
    # The demo cohort's saddle (3 x 3 x 4 mm voxels) on two lattice spacings.
    sid, ph = P.cohort_specs(4, size="demo")[3]
    assert ph.shape == "saddle"
    for spacing in (4.0, 6.0):
        v, t, truth = P.phantom_mesh(ph, spacing=spacing, layers=2)
        mesh = TetMesh(v, t)
        lab, info = label_sides(mesh, rim_width=15.0)
        tl = truth["labels"][mesh.vertex_map >= 0]
        side = np.isin(lab, (FETAL, MATERNAL)) & np.isin(tl, (1, 2))
        assert (lab[side] == tl[side]).mean() >= MIN_ACCURACY, (spacing, info)


# Image evidence.  Measured on fluid4d / saddle / oblique seeds 0-2 with noise 0.1-0.15
# and 3 frames: contrast 0.44-0.46 with fluid and wall around the organ (-0.44 to -0.46
# with the sides swapped), |contrast| <= 0.012 on the plain image; threshold 0.1.
@pytest.mark.slow
def test_image_evidence_agrees_disagrees_and_abstains():
    ph, r, mesh, labels, info, _ = _label_family("fluid4d", 0)
    vs = float(min(ph.voxel_size))
    img = ph.image(r, frames=3, surroundings=True)
    assert img.ndim == 4
    e = image_side_evidence(mesh.verts, mesh.boundary_faces, labels, img, r["affine"], vs)
    assert e["agrees"] is True and e["contrast"] > 0.3
    assert e["fetal_median"] > 1.5 > 1.0 > e["maternal_median"]
    s = image_side_evidence(mesh.verts, mesh.boundary_faces, swap_sides(labels), img,
                            r["affine"], vs)
    assert s["agrees"] is False and s["contrast"] < -0.3
    plain = ph.image(r, frames=3)
    n = image_side_evidence(mesh.verts, mesh.boundary_faces, labels, plain, r["affine"], vs)
    assert n["agrees"] is None and abs(n["contrast"]) < 0.05
    assert n["n_fetal"] > 100 and n["n_maternal"] > 100
