"""Phantom generator invariants: exact inverses, truth reproduces the mask, labels match
the geometry, seeded and bitwise reproducible, files and manifest as documented."""
from __future__ import annotations

import csv
import hashlib

import numpy as np
import pytest

from torch_flatten import phantoms as P
from torch_flatten.mesh import tet_signed_volumes

SHAPES = ("bowl", "wrap", "fold", "saddle", "flat")


def _flat_samples(ph, n=4000, seed=0):
    rng = np.random.default_rng(seed)
    a, b = ph.semi_axes
    u, v = rng.uniform(-a, a, 3 * n), rng.uniform(-b, b, 3 * n)
    m = (u / a) ** 2 + (v / b) ** 2 <= 0.999
    u, v = u[m][:n], v[m][:n]
    w = rng.uniform(-0.999, 0.999, len(u)) * ph.half_thickness(u, v)
    return np.stack([u, v, w], 1)


@pytest.mark.parametrize("shape", SHAPES)
def test_inverse_is_exact_and_map_orientation_preserving(shape):
    ph = P.make_phantom(shape, seed=4)
    flat = _flat_samples(ph)
    world = ph.to_scanner(flat)
    back, inside = ph.to_flat(world)
    assert inside.all()
    np.testing.assert_allclose(back, flat, atol=1e-8)
    eps = 1e-5
    jac = np.stack([(ph.to_scanner(flat + eps * e) - ph.to_scanner(flat - eps * e)) / (2 * eps)
                    for e in np.eye(3)], 2)
    assert np.linalg.det(jac).min() > 0.05


@pytest.mark.parametrize("shape", ("bowl", "fold", "saddle"))
def test_rasterised_truth_reproduces_mask(shape):
    ph = P.make_phantom(shape, seed=1, scale=0.5, voxel_size=(3.0, 3.0, 4.0))
    r = ph.rasterize()
    mask = r["mask"].astype(bool)
    fin = np.isfinite(r["coords"]).all(-1)
    assert mask.sum() > 500
    assert np.array_equal(mask, fin)
    # True coordinates of voxels inside map back exactly onto their voxel centres.
    ijk = np.argwhere(mask)
    world = ijk @ r["affine"][:3, :3].T + r["affine"][:3, 3]
    np.testing.assert_allclose(ph.to_scanner(r["coords"][mask].astype(float)), world, atol=2e-3)
    assert ph.inside_flat(r["coords"][mask].astype(float)).all()
    # The grid leaves a margin: no mask voxel on the grid faces.
    for ax in range(3):
        assert not mask.take(0, axis=ax).any() and not mask.take(-1, axis=ax).any()
    # One piece, no holes.
    from scipy import ndimage
    assert ndimage.label(mask)[1] == 1
    assert ndimage.binary_fill_holes(mask).sum() == mask.sum()


def test_side_labels_match_geometry():
    ph = P.make_phantom("wrap", seed=2, scale=0.5)
    r = ph.rasterize()
    side, coords = r["side"], r["coords"]
    for lab, sign in ((1, 1.0), (2, -1.0)):
        w = coords[side == lab][:, 2]
        assert len(w) > 50 and np.all(sign * w > 0)
    # On the mesh: true labels of top/bottom vertices agree with the point labeller
    # away from the rim.
    verts, tets, truth = P.phantom_mesh(ph, spacing=4.0, layers=2)
    lab = ph.side_labels(verts)
    a, b = ph.semi_axes
    f = truth["flat"]
    inner = (f[:, 0] / a) ** 2 + (f[:, 1] / b) ** 2 < 0.7
    sel = np.isin(truth["labels"], (1, 2)) & inner
    assert sel.sum() > 50 and np.array_equal(lab[sel], truth["labels"][sel])


@pytest.mark.parametrize("shape", SHAPES)
def test_phantom_mesh_truth(shape):
    ph = P.make_phantom(shape, seed=3)
    verts, tets, truth = P.phantom_mesh(ph, spacing=10.0, layers=2)
    assert tets.dtype == np.int64 and (tet_signed_volumes(verts, tets) > 0).all()
    np.testing.assert_allclose(ph.to_scanner(truth["flat"]), verts, atol=1e-9)
    lab = truth["labels"]
    t = ph.half_thickness(truth["flat"][:, 0], truth["flat"][:, 1])
    np.testing.assert_allclose(truth["flat"][lab == 1, 2], t[lab == 1])
    np.testing.assert_allclose(truth["flat"][lab == 2, 2], -t[lab == 2])
    assert (lab == 1).sum() == (lab == 2).sum() > 0 and (lab == 3).sum() > 0
    assert min(ph.t_rim, ph.t_center) < truth["h"] < max(ph.t_rim, ph.t_center)


def test_phantom_mesh_from_shape_name():
    v1, t1, tr1 = P.phantom_mesh("fold", 10.0, seed=5, scale=0.5)
    v2, t2, tr2 = P.phantom_mesh(P.make_phantom("fold", seed=5, scale=0.5), 10.0)
    assert np.array_equal(v1, v2) and np.array_equal(t1, t2)
    assert tr1["phantom"].to_dict() == tr2["phantom"].to_dict()


def test_full_size_mesh_is_paper_sized():
    verts, tets, _ = P.phantom_mesh(P.make_phantom("bowl", seed=0), spacing=6.0, layers=2)
    assert 4000 < len(tets) < 12000


def test_constant_thickness_matches_curved_slab_mesh():
    ph = P.Phantom(shape="bowl", semi_axes=(60.0, 40.0), t_center=9.0, t_rim=9.0, radius=60.0)
    v1, t1, tr1 = P.phantom_mesh(ph, spacing=6.0, layers=3, scanner=False)
    v2, t2, tr2 = P.curved_slab_mesh()
    np.testing.assert_allclose(v1, v2, atol=1e-9)
    assert np.array_equal(t1, t2) and np.array_equal(tr1["labels"], tr2["labels"])


def test_bend_points_new_shapes_agree_with_phantom():
    ph = P.Phantom(shape="fold", radius=20.0, fold_at=15.0, fold_angle=2.0)
    flat = _flat_samples(ph, 200)
    np.testing.assert_allclose(P.bend_points(flat, "fold", 20.0, fold_at=15.0, fold_angle=2.0,
                                             extent=120.0), ph.bend(flat), atol=1e-9)
    ph = P.Phantom(shape="saddle", radius=200.0, radius2=260.0)
    np.testing.assert_allclose(P.bend_points(flat, "saddle", 200.0, radius2=260.0, extent=120.0),
                               ph.bend(flat), atol=1e-9)
    with pytest.raises(ValueError):
        P.bend_points(flat, "banana")


def test_seeded_and_bitwise_reproducible(tmp_path):
    a = P.make_phantom("fold", seed=11, scale=0.5)
    b = P.make_phantom("fold", seed=11, scale=0.5)
    c = P.make_phantom("fold", seed=12, scale=0.5)
    assert a.to_dict() == b.to_dict() != c.to_dict()
    # One number means isotropic voxels, the same phantom as the (3,) spelling.
    iso = P.make_phantom("fold", seed=11, scale=0.5, voxel_size=2.5)
    assert iso.to_dict() == P.make_phantom("fold", seed=11, scale=0.5,
                                           voxel_size=(2.5, 2.5, 2.5)).to_dict()
    assert tuple(iso.voxel_size) == (2.5, 2.5, 2.5)
    assert P.Phantom.from_dict(a.to_dict()).to_dict() == a.to_dict()
    p1 = P.write_phantom(a, tmp_path / "one", "s", frames=3)
    p2 = P.write_phantom(b, tmp_path / "two", "s", frames=3)
    for k in ("seg", "image", "truth_coords", "truth"):
        h1 = hashlib.sha256(open(p1[k], "rb").read()).hexdigest()
        h2 = hashlib.sha256(open(p2[k], "rb").read()).hexdigest()
        assert h1 == h2, k
    import nibabel as nib
    img = nib.load(p1["image"])
    assert img.shape[-1] == 3 and img.ndim == 4 and img.get_data_dtype() == np.float32
    seg = nib.load(p1["seg"])
    np.testing.assert_allclose(seg.header.get_zooms()[:3], a.voxel_size)
    t = P.load_truth(p1["truth"])
    assert t["phantom"].to_dict() == a.to_dict()
    assert np.array_equal(np.asarray(seg.dataobj).astype(bool), np.isfinite(t["coords"]).all(-1))
    # Cotyledons are hyperintense: the texture at their centres beats the mean.
    cu, cv = np.array(a.cotyledons)[:, 0], np.array(a.cotyledons)[:, 1]
    at = a.texture(np.stack([cu, cv, -0.3 * a.half_thickness(cu, cv)], 1))
    inside = np.asarray(img.dataobj)[..., 0][np.asarray(seg.dataobj) > 0]
    assert np.median(at) > np.median(inside) + 0.2


def test_make_cohort_demo(tmp_path):
    rows = P.make_cohort(tmp_path, n=2, size="demo")
    with open(tmp_path / "manifest.csv") as f:
        reader = csv.reader(f)
        header = next(reader)
        body = list(reader)
    assert header[:3] == ["id", "seg", "image"] and len(body) == 2
    assert [r["shape"] for r in rows] == ["bowl", "wrap"]
    for r in rows:
        assert r["seg"].endswith(f"{r['id']}_seg.nii.gz")
        assert r["image"].endswith(f"{r['id']}_image.nii.gz")
        assert (tmp_path / f"{r['id']}_truth.npz").exists()
    specs = P.cohort_specs(28)
    shapes = [ph.shape for _, ph in specs]
    assert len(specs) == 28 and {s: shapes.count(s) for s in set(shapes)} == \
        {"bowl": 12, "wrap": 8, "fold": 4, "saddle": 4}
    assert sum(ph.voxel_size != (3.0, 3.0, 3.0) for _, ph in specs) == 7


# sha256 of the default phantoms, computed on the generator before the families were
# added: the demo cohort's rasters and 2-frame images, the full cohort's parameters.
DEMO_COHORT_SHA = "bc55ed395c52b0c4d6f1cf68bc0482ac7316b0a95db7c288c161f35f61b00239"
FULL_PARAMS_SHA = "afed802cadba9ca48ef080ee87e4350adf5e990f0433e2b8a953a330c9c60511"


def _cohort_sha(specs, rasters):
    import json
    m = hashlib.sha256()
    for sid, ph in specs:
        m.update(sid.encode())
        m.update(json.dumps(ph.to_dict(), sort_keys=True).encode())
        if rasters:
            r = ph.rasterize()
            for k in ("mask", "side", "coords", "affine"):
                m.update(np.ascontiguousarray(r[k]).tobytes())
            m.update(ph.image(r, frames=2).tobytes())
    return m.hexdigest()


def test_default_cohort_bitwise_unchanged_by_families():
    assert _cohort_sha(P.cohort_specs(4, size="demo"), True) == DEMO_COHORT_SHA
    assert _cohort_sha(P.cohort_specs(28), False) == FULL_PARAMS_SHA


@pytest.mark.parametrize("family", P.FAMILIES)
def test_family_truth(family):
    ph = P.make_family(family, seed=0)
    assert P.Phantom.from_dict(ph.to_dict()).to_dict() == ph.to_dict()
    r = ph.rasterize()
    mask, side, coords = r["mask"].astype(bool), r["side"], r["coords"]
    organ = np.isfinite(coords).all(-1)
    # Fetal / maternal truth of organ boundary voxels is the sign of the true height.
    for lab, sign in ((1, 1.0), (2, -1.0)):
        sel = (side == lab) & organ
        assert sel.sum() > 30 and np.all(sign * coords[sel][:, 2] > 0)
    assert not (r["artefact"] & ~mask).any() and (side[r["artefact"]] == P.ARTEFACT).all()
    # Organ voxels map back onto their voxel centres through the (possibly oblique) affine.
    ijk = np.argwhere(organ & mask)
    world = ijk @ r["affine"][:3, :3].T + r["affine"][:3, 3]
    np.testing.assert_allclose(ph.to_scanner(coords[organ & mask].astype(float)), world,
                               atol=2e-3)
    from scipy import ndimage
    n_pieces = ndimage.label(mask, np.ones((3, 3, 3), bool))[1]
    filled = ndimage.binary_fill_holes(mask).sum() - mask.sum()
    border = mask[[0, -1]].any() or mask[:, [0, -1]].any() or mask[:, :, [0, -1]].any()
    if family != "speckle":                           # speckle may do either
        assert (n_pieces > 1) == (family == "islands")
        assert (filled > 0) == (family == "holes")
    assert bool(border) == (family == "fov_cut")
    assert (r["artefact"].sum() > 0) == (family in ("islands", "spur", "bridge"))
    if family == "oblique":
        assert np.abs(r["affine"][:3, :3] - np.diag(np.diag(r["affine"][:3, :3]))).max() > 0.1


@pytest.mark.parametrize("family", ["lobulated", "bilobed"])
def test_outline_families_mesh_with_truth(family):
    ph = P.make_family(family, seed=1)
    verts, tets, truth = P.phantom_mesh(ph, spacing=5.0, layers=2)
    assert (tet_signed_volumes(verts, tets) > 0).all()
    f = truth["flat"]
    assert ph.inside_outline(f[:, 0], f[:, 1]).mean() > 0.7
    lab = ph.side_labels(verts)
    inner = ph.outline_distance(f[:, 0], f[:, 1]) < -8.0
    sel = np.isin(truth["labels"], (1, 2)) & inner
    assert sel.sum() > 50 and np.array_equal(lab[sel], truth["labels"][sel])
    if family == "bilobed":                           # the neck is thinner than the lobes
        c = ph.outline_params["sep"]
        assert ph.half_thickness(np.array([0.0]), np.array([0.0]))[0] < \
            ph.half_thickness(np.array([c]), np.array([0.0]))[0]


def test_surroundings_fluid_fetal_wall_maternal():
    ph = P.make_family("fluid4d", seed=0)
    r = ph.rasterize()
    out = ph.surroundings(r)
    from scipy import ndimage
    mask = r["mask"].astype(bool)
    shell = ndimage.binary_dilation(mask, iterations=2) & ~mask
    ijk = np.argwhere(shell)
    lab = ph.side_labels(ijk @ r["affine"][:3, :3].T + r["affine"][:3, 3])
    vals = out[tuple(ijk.T)]
    assert np.median(vals[lab == 1]) == P.FLUID and np.median(vals[lab == 2]) == P.WALL
    img = ph.image(r, frames=3, surroundings=True)
    assert img.shape == mask.shape + (3,) and np.isfinite(img).all()
