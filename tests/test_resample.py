"""Unit tests of torch_flatten.resample: point location and resampling both ways."""
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from conftest import rotation
from torch_flatten.phantoms import curved_slab_mesh
from torch_flatten import resample as rs


def _small_mesh():
    verts, tets, truth = curved_slab_mesh(semi_axes=(14.0, 10.0), half_thickness=4.0,
                                          spacing=4.0, layers=2, shape="bowl", radius=30.0)
    return verts, tets, truth


def _brute_force(points, verts, tets, tol):
    """For each point: the set of containing tets and the best score (reference)."""
    v = verts[tets]
    T = np.transpose(v[:, 1:] - v[:, :1], (0, 2, 1))
    tinv = np.linalg.inv(T)
    d = points[:, None, :] - v[None, :, 0, :]                 # (P, K, 3)
    b = np.einsum("kij,pkj->pki", tinv, d)
    bary = np.concatenate([1 - b.sum(2, keepdims=True), b], 2)
    score = bary.min(2)                                       # (P, K)
    return score, bary


@pytest.mark.parametrize("device", ["cpu"] + (["cuda"] if torch.cuda.is_available() else []))
def test_locate_grid_matches_brute_force(device):
    verts, tets, _ = _small_mesh()
    # A grid in an oblique anisotropic frame: voxel coordinates of the vertices.
    aff = np.eye(4)
    aff[:3, :3] = rotation(0.3, 0.2, -0.5) * np.array([1.7, 2.1, 1.3])
    aff[:3, 3] = verts.min(0) - 4.0
    vox = rs.world_to_voxel(verts, aff)
    shape = tuple(int(np.ceil(x)) + 2 for x in vox.max(0))
    tet, bary = rs.locate_grid(torch.as_tensor(vox, device=device), tets, shape,
                               chunk_pairs=997)          # many small chunks
    tet, bary = tet.cpu().numpy(), bary.cpu().numpy()
    pts = np.stack(np.unravel_index(np.arange(np.prod(shape)), shape), 1).astype(float)
    score, ref_bary = _brute_force(pts, vox, tets, rs.LOCATE_TOL)
    inside_ref = (score >= -rs.LOCATE_TOL).any(1)
    assert inside_ref.sum() > 100
    np.testing.assert_array_equal(tet >= 0, inside_ref)
    idx = np.flatnonzero(inside_ref)
    best = score[idx].max(1)
    np.testing.assert_allclose(score[idx, tet[idx]], best, atol=1e-12)
    # Deterministic tie break: lowest tet index among the best.
    first = np.argmax(score[idx] >= best[:, None] - 0.0, axis=1)
    np.testing.assert_array_equal(tet[idx], first)
    np.testing.assert_allclose(bary[idx], ref_bary[idx, tet[idx]], atol=1e-10)
    assert np.all(bary[idx].min(1) >= -rs.LOCATE_TOL)
    np.testing.assert_allclose(bary[idx].sum(1), 1.0, atol=1e-12)


def test_locate_grid_candidates_and_empty():
    verts, tets, _ = _small_mesh()
    vox = verts - verts.min(0) + 1.0
    shape = tuple(int(np.ceil(x)) + 2 for x in vox.max(0))
    full, _ = rs.locate_grid(vox, tets, shape)
    cand = np.zeros(shape, bool)
    cand[::2] = True
    part, _ = rs.locate_grid(vox, tets, shape, candidates=cand)
    full, part = full.numpy(), part.numpy()
    np.testing.assert_array_equal(part[cand.ravel()], full[cand.ravel()])
    assert np.all(part[~cand.ravel()] == -1)
    # A grid away from the mesh: nothing located.
    none, _ = rs.locate_grid(vox + 1000.0, tets, shape)
    assert (none.numpy() == -1).all()


def test_locate_points_extrapolates_near_surface():
    verts, tets, _ = _small_mesh()
    cent = verts[tets].mean(1)
    t, b = rs.locate_points(cent[:50], verts, tets)
    np.testing.assert_array_equal(t.numpy(), np.arange(50))
    np.testing.assert_allclose(b.numpy(), 0.25, atol=1e-12)
    # A point slightly outside: barycentrics of the chosen tet reproduce it exactly.
    p = verts[np.argmax(verts[:, 2])] + np.array([0, 0, 0.3])
    t, b = rs.locate_points(p[None], verts, tets)
    back = (b.numpy()[0][:, None] * verts[tets[t.numpy()[0]]]).sum(0)
    np.testing.assert_allclose(back, p, atol=1e-10)
    assert b.numpy().min() < 0


def _affine_case():
    """Rest mesh bent; 'flat' = a known affine map of it; a linear image on an oblique grid."""
    verts, tets, truth = _small_mesh()
    A = rotation(0.4, -0.3, 0.8) @ np.diag([1.2, 0.9, 1.1])
    t = np.array([3.0, -2.0, 1.0])
    flat = verts @ A.T + t
    in_aff = np.eye(4)
    in_aff[:3, :3] = rotation(-0.2, 0.35, 0.1) * np.array([1.5, 1.2, 2.0])
    # Place the grid so the mesh is well inside (margin >= 2 voxels).
    in_aff[:3, 3] = 0.0
    v = rs.world_to_voxel(verts, in_aff)
    in_aff[:3, 3] = in_aff[:3, :3] @ (v.min(0) - 3.0)
    v = rs.world_to_voxel(verts, in_aff)
    shape = tuple(int(np.ceil(x)) + 4 for x in v.max(0))
    c = np.array([0.7, -1.3, 2.1])
    ijk = np.stack(np.meshgrid(*[np.arange(s) for s in shape], indexing="ij"), -1)
    world = ijk @ in_aff[:3, :3].T + in_aff[:3, 3]
    image = (world @ c + 50.0).astype(np.float64)
    res = SimpleNamespace(verts=flat, rest_verts=verts, tets=tets, labels=truth["labels"])
    return res, A, t, c, image, in_aff, shape


def test_known_affine_map_resamples_linear_image_exactly():
    res, A, t, c, image, in_aff, shape = _affine_case()
    fm = rs.FlatMap.from_result(res, shape, in_aff, spacing=1.0)
    flat_img = fm.to_template(image)
    mask = fm.flat_mask().astype(bool)
    assert mask.sum() > 200
    ijk = np.stack(np.nonzero(mask), 1).astype(float)
    q = ijk @ fm.template_affine[:3, :3].T + fm.template_affine[:3, 3]
    p = (q - t) @ np.linalg.inv(A).T                       # rest-space point
    expect = p @ c + 50.0
    np.testing.assert_allclose(flat_img[mask], expect, rtol=0, atol=2e-3)  # float32 image
    assert np.all(flat_img[~mask] == 0)
    # 4D: every frame with the same map.
    four = np.stack([image, 2 * image - 7.0], -1)
    flat4 = fm.to_template(four)
    assert flat4.shape == flat_img.shape + (2,)
    np.testing.assert_allclose(flat4[..., 0], flat_img, atol=1e-4)
    np.testing.assert_allclose(flat4[..., 1][mask], 2 * flat_img[mask] - 7.0, atol=5e-3)


def test_masked_forward_resampling_keeps_background_out():
    """An image constant over the placenta and 0 outside: plain trilinear blends the
    zeros into the flat surface voxels; with the segmentation as mask every flat voxel
    gets exactly the placenta value, and voxels away from the edge are unchanged."""
    res, A, t, c, image, in_aff, shape = _affine_case()
    fm = rs.FlatMap.from_result(res, shape, in_aff, spacing=1.0)
    src = rs.world_to_voxel(res.rest_verts, in_aff)
    tet, _ = rs.locate_grid(src, res.tets, shape)
    seg = (tet.numpy() >= 0).reshape(shape)          # voxel centres inside the rest mesh
    vol = np.where(seg, 100.0, 0.0)
    inside = fm.flat_mask().astype(bool)
    plain = fm.to_template(vol)
    masked = fm.to_template(vol, mask=seg)
    assert plain[inside].min() < 90.0                # background leaked in at the surface
    np.testing.assert_allclose(masked[inside], 100.0, rtol=0, atol=1e-4)
    assert np.all(masked[~inside] == 0)
    # Linear image: where all 8 neighbours are in the mask the two agree.
    lin_plain, lin_masked = fm.to_template(image), fm.to_template(image, mask=seg)
    deep = inside & (np.abs(plain - 100.0) < 1e-4)
    assert deep.sum() > 0.3 * inside.sum()
    np.testing.assert_allclose(lin_masked[deep], lin_plain[deep], atol=1e-4)
    with pytest.raises(ValueError, match="mask grid"):
        fm.to_template(vol, mask=seg[:-1])


def test_coords_and_inverse_map_of_known_affine():
    res, A, t, c, image, in_aff, shape = _affine_case()
    fm = rs.FlatMap.from_result(res, shape, in_aff, spacing=1.0)
    # Input voxels inside the rest mesh: the mask; coords there are exactly A p + t.
    src = rs.world_to_voxel(res.rest_verts, in_aff)
    tet, _ = rs.locate_grid(src, res.tets, shape)
    mask = (tet.numpy() >= 0).reshape(shape)
    # Add a ring of voxels just outside the mesh to exercise the extrapolation.
    import scipy.ndimage as ndi
    mask2 = ndi.binary_dilation(mask)
    coords, info = fm.coords(mask2)
    assert info["voxels"] == mask2.sum()
    assert info["extrapolated_voxels"] == (mask2 & ~mask).sum() > 0
    ijk = np.stack(np.nonzero(mask2), 1).astype(float)
    world = ijk @ in_aff[:3, :3].T + in_aff[:3, 3]
    # Extrapolated affine maps are exact for a globally affine map.
    np.testing.assert_allclose(coords[mask2], world @ A.T + t, atol=1e-3)
    assert np.isnan(coords[~mask2]).all()
    # Template volume linear in template mm comes back as the same function of A p + t.
    tshape, taff = fm.template_shape, fm.template_affine
    tijk = np.stack(np.meshgrid(*[np.arange(s) for s in tshape], indexing="ij"), -1)
    tq = tijk @ taff[:3, :3].T + taff[:3, 3]
    g = np.array([0.5, 1.5, -1.0])
    tvol = (tq @ g).astype(np.float32)
    back = fm.to_original(tvol, coords, order=1, masked=False)   # exact for linear
    np.testing.assert_allclose(back[mask2], (world @ A.T + t) @ g, atol=2e-3)
    # Labels (nearest): a label volume comes back with the labels of the nearest voxel.
    lab = (tq[..., 2] > np.median(tq[..., 2])).astype(np.uint8) + 1
    lb = fm.to_original(lab, coords, order=0)
    assert lb.dtype == np.uint8
    assert set(np.unique(lb[mask2])) <= {1, 2}
    assert np.all(lb[~mask2] == 0)


def test_template_grid_and_labels():
    verts, tets, truth = curved_slab_mesh(semi_axes=(14.0, 10.0), half_thickness=4.0,
                                          spacing=4.0, layers=2, shape="flat")
    shape, aff = rs.template_grid(verts, 1.0)
    lo = aff[:3, 3]
    hi = lo + (np.array(shape) - 1) * 1.0
    assert np.all(lo <= verts.min(0) - 1.0 + 1e-9) and np.all(hi >= verts.max(0) + 1.0 - 1e-9)
    res = SimpleNamespace(verts=verts, rest_verts=verts, tets=tets, labels=truth["labels"])
    fm = rs.FlatMap.from_result(res, (4, 4, 4), np.eye(4), spacing=1.0)
    lab = fm.flat_labels()
    mask = fm.flat_mask().astype(bool)
    np.testing.assert_array_equal(lab > 0, mask)
    ijk = np.stack(np.nonzero(mask), 1)
    z = (ijk @ aff[:3, :3].T + aff[:3, 3])[:, 2]
    vals = lab[mask]
    assert np.all(z[vals == 1] >= 4.0 - 1.0 - 1e-9)
    assert np.all(z[vals == 2] <= -4.0 + 1.0 + 1e-9)
    assert (vals == 4).sum() > 0 and (vals == 1).sum() > 0 and (vals == 2).sum() > 0


def test_sample_linear_and_nearest():
    vol = np.arange(4 * 5 * 6, dtype=np.float32).reshape(4, 5, 6)
    pts = torch.tensor([[1.0, 2.0, 3.0], [1.5, 2.5, 3.5], [-5.0, 0, 0], [2.49, 3.51, 0.2]])
    lin = rs.sample_linear(vol, pts).numpy()
    assert lin[0] == vol[1, 2, 3]
    assert np.isclose(lin[1], vol[1:3, 2:4, 3:5].mean())
    assert lin[2] == 0
    near = rs.sample_nearest(vol, pts).numpy()
    assert near[0] == vol[1, 2, 3] and near[2] == 0 and near[3] == vol[2, 4, 0]


def test_sample_linear_masked_renormalises_and_falls_back_to_nearest_masked_voxel():
    vol = np.arange(6 * 6 * 6, dtype=np.float32).reshape(6, 6, 6)
    mask = np.zeros((6, 6, 6), bool)
    mask[1:3, 1:3, 1:3] = True
    pts = torch.tensor([[2.5, 2.0, 2.0],     # half its corners masked: their mean
                        [3.5, 2.0, 2.0],     # no masked corner, 1.5 voxels from [2,2,2]
                        [4.5, 4.5, 4.5],     # 2.5 * sqrt(3) voxels away: beyond reach
                        [1.25, 1.5, 1.75]])  # all corners masked: plain trilinear
    out = rs.sample_linear(vol, pts, mask=mask).numpy()
    assert out[0] == vol[2, 2, 2]
    assert out[1] == vol[2, 2, 2]
    assert out[2] == 0
    np.testing.assert_allclose(out[3], rs.sample_linear(vol, pts[3:]).numpy()[0], rtol=1e-6)
    # reach=0 keeps the strict normalised convolution; a 4D volume falls back frame-wise.
    assert rs.sample_linear(vol, pts, mask=mask, reach=0).numpy()[1] == 0
    vol4 = np.stack([vol, -vol], -1)
    out4 = rs.sample_linear(vol4, pts, mask=mask).numpy()
    np.testing.assert_array_equal(out4[:, 0], out)
    np.testing.assert_array_equal(out4[:, 1], -out)
    # An empty mask: nothing to fall back on.
    assert np.all(rs.sample_linear(vol, pts, mask=np.zeros_like(mask)).numpy() == 0)


def _nearest_masked_reference(points, mask, values, reach):
    """Brute force: the value of the masked voxel nearest each point (index space), or 0
    when the nearest is farther than ``reach``; a point whose rounded voxel is masked
    reads that voxel."""
    ijk = np.stack(np.nonzero(mask), 1).astype(float)
    d = np.linalg.norm(points[:, None, :] - ijk[None], axis=2)
    best = d.argmin(1)
    out = values[tuple(ijk[best].astype(int).T)]
    return np.where(d.min(1) <= reach, out, 0)


def test_sample_nearest_masked_reads_the_nearest_masked_voxel():
    rng = np.random.default_rng(3)
    vol = rng.integers(1, 50, size=(7, 6, 5)).astype(np.uint8)
    mask = np.zeros(vol.shape, bool)
    mask[2:5, 1:4, 1:4] = True
    mask[3, 2, 2] = False                             # a hole: its points read a neighbour
    pts = np.concatenate([rng.uniform(-1.5, 7.5, size=(400, 3)),
                          [[3.1, 2.0, 1.9], [6.0, 5.0, 4.0], [2.2, 2.3, 1.6]]])
    out = rs.sample_nearest(vol, torch.as_tensor(pts), mask=mask, reach=2.0).numpy()
    assert out.dtype == np.uint8
    ref = _nearest_masked_reference(pts, mask, vol, 2.0)
    np.testing.assert_array_equal(out, ref)
    assert out[-3] != vol[3, 2, 2] and out[-3] > 0    # the hole is not read
    assert out[-2] == 0                               # beyond reach: fill
    assert out[-1] == vol[2, 2, 2]                    # rounded voxel masked: plain nearest
    assert (out > 0).sum() > 50 and (out == 0).sum() > 50
    # 4D volumes read the same voxel in every frame; a mask on another grid is refused.
    vol4 = np.stack([vol, vol + 100], -1)
    out4 = rs.sample_nearest(vol4, torch.as_tensor(pts), mask=mask, fill=7).numpy()
    np.testing.assert_array_equal(out4[:, 0], np.where(ref > 0, ref, 7))
    np.testing.assert_array_equal(out4[:, 1], np.where(ref > 0, ref + 100, 7))
    with pytest.raises(ValueError, match="mask grid"):
        rs.sample_nearest(vol, torch.as_tensor(pts), mask=mask[:-1])


def test_to_original_gives_every_mask_voxel_the_nearest_flat_label():
    """Mask voxels at the surface (and a ring outside the mesh, extrapolated) map to
    template points between the flat mask's rim voxels and the zeros outside it: each
    must read the label of the flat-mask voxel nearest its coordinates, never 0."""
    from scipy.spatial import cKDTree
    import scipy.ndimage as ndi

    res, A, t, c, image, in_aff, shape = _affine_case()
    fm = rs.FlatMap.from_result(res, shape, in_aff, spacing=1.0)
    src = rs.world_to_voxel(res.rest_verts, in_aff)
    tet, _ = rs.locate_grid(src, res.tets, shape)
    mask = ndi.binary_dilation((tet.numpy() >= 0).reshape(shape))
    coords, info = fm.coords(mask)
    assert info["extrapolated_voxels"] > 0
    labels = fm.flat_labels()
    flat_mask = fm.flat_mask()
    taff = fm.template_affine
    # Reference: nearest non-zero flat-label voxel centre in template mm.
    nz = np.stack(np.nonzero(labels), 1)
    tree = cKDTree(nz @ taff[:3, :3].T + taff[:3, 3])
    _, idx = tree.query(coords[mask].astype(np.float64))
    expect = labels[tuple(nz[idx].T)]
    plain = fm.to_original(labels, coords, order=0, masked=False)
    assert (plain[mask] == 0).sum() > 0.03 * mask.sum()    # what a plain read loses
    back = fm.to_original(labels, coords, order=0)
    assert back.dtype == np.uint8
    assert np.all(back[mask] > 0)
    assert np.mean(back[mask] == expect) >= 0.99
    assert np.all(back[~mask] == 0)
    np.testing.assert_array_equal(fm.to_original(flat_mask, coords, order=0)[mask], 1)
    lin = fm.to_original(flat_mask.astype(np.float32), coords, order=1)
    np.testing.assert_allclose(lin[mask], 1.0, atol=1e-6)
    with pytest.raises(ValueError, match="template grid"):
        fm.to_original(labels[:-1], coords)


def test_map_to_original_masks_on_its_own_grid_and_warns_on_another():
    res, A, t, c, image, in_aff, shape = _affine_case()
    fm = rs.FlatMap.from_result(res, shape, in_aff, spacing=1.0)
    src = rs.world_to_voxel(res.rest_verts, in_aff)
    tet, _ = rs.locate_grid(src, res.tets, shape)
    mask = (tet.numpy() >= 0).reshape(shape)
    coords, _ = fm.coords(mask)
    flat_mask = fm.flat_mask()
    # The same grid up to float32 rounding of the affine still reads only the flat mask.
    near = fm.template_affine + 2e-5
    import warnings
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        back = rs.map_to_original(fm, flat_mask, coords=coords, template_affine=near)
    assert np.all(back[mask] == 1)
    # Another grid (one voxel shift): sampled plainly, with a warning.
    moved = fm.template_affine.copy()
    moved[:3, 3] += 1.0
    with pytest.warns(UserWarning, match="not on the result's template grid"):
        rs.map_to_original(fm, flat_mask, coords=coords, template_affine=moved)
    from torch_flatten.errors import ArgumentError
    with pytest.raises(ArgumentError, match="order"):
        rs.map_to_original(fm, flat_mask, order=2, coords=coords)
    with pytest.raises(ArgumentError, match="reach_mm"):
        rs.map_to_original(fm, flat_mask, coords=coords, reach_mm=float("nan"))
    # reach_mm=0 keeps the plain nearest read inside the flat mask only.
    strict = rs.map_to_original(fm, flat_mask, coords=coords, reach_mm=0)
    assert set(np.unique(strict[mask])) <= {0, 1}
