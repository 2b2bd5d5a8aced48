"""NIfTI to mesh file, module by module: torch_flatten.nifti (loading, validation),
torch_flatten.mask (label choice, clean-up, field-of-view cut, h), torch_flatten.surface
(marching cubes) and torch_flatten.mesh_io (mesh files)."""
import os

import numpy as np
import pytest

from conftest import make_phantom, reorient, save_nifti
from torch_flatten import mask as mk
from torch_flatten import mesh_io, nifti, surface
from torch_flatten.errors import InputError


def _slab_mask(shape=(30, 32, 20), z=(7, 13)):
    m = np.zeros(shape, bool)
    m[5:-5, 5:-5, z[0]:z[1]] = True
    return m


def test_load_errors(tmp_path):
    with pytest.raises(InputError, match="does not exist") as e:
        nifti.load_segmentation(tmp_path / "nope.nii.gz")
    assert e.value.path.endswith("nope.nii.gz")
    txt = tmp_path / "seg.nii.gz"
    txt.write_text("not an image")
    with pytest.raises(InputError, match="not a readable NIfTI"):
        nifti.load_segmentation(txt)
    two_d = save_nifti(tmp_path / "flat.nii.gz", np.ones((10, 12), np.uint8), np.eye(4))
    with pytest.raises(InputError, match="2D"):
        nifti.load_segmentation(two_d)
    slab = save_nifti(tmp_path / "slab.nii.gz", np.ones((10, 12, 1), np.uint8), np.eye(4))
    with pytest.raises(InputError, match="2D"):
        nifti.load_segmentation(slab)
    with pytest.raises(InputError, match="folder"):
        nifti.load_segmentation(tmp_path)


def test_image_grid_checks(tmp_path):
    aff = np.diag([2.0, 2.0, 3.0, 1.0])
    seg = nifti.load_segmentation(save_nifti(tmp_path / "s.nii.gz", _slab_mask().astype(np.uint8), aff))
    ok = save_nifti(tmp_path / "i.nii.gz", np.random.rand(30, 32, 20, 3).astype(np.float32), aff)
    assert nifti.load_image(ok, seg).n_frames == 3
    bad = save_nifti(tmp_path / "b.nii.gz", np.zeros((30, 32, 21), np.float32), aff)
    with pytest.raises(InputError, match="grid"):
        nifti.load_image(bad, seg)
    aff2 = aff.copy()
    aff2[0, 3] += 1.0
    moved = save_nifti(tmp_path / "m.nii.gz", np.zeros((30, 32, 20), np.float32), aff2)
    with pytest.raises(InputError, match="affine") as e:
        nifti.load_image(moved, seg)
    assert e.value.path.endswith("m.nii.gz")
    data = np.zeros((30, 32, 20), np.float32)
    data[3, 4, 5] = np.nan
    nan = save_nifti(tmp_path / "n.nii.gz", data, aff)
    with pytest.raises(InputError, match="NaN"):
        nifti.load_image(nan, seg)


def test_select_label():
    data = np.zeros((8, 8, 8), np.int16)
    data[2:4, 2:4, 2:4] = 3
    data[5:7, 5:7, 5:7] = 1
    vol = nifti.Volume(data, np.eye(4), None, "seg.nii")
    assert mk.select_label(vol).sum() == 16
    assert mk.select_label(vol, 3).sum() == 8
    with pytest.raises(InputError, match="label 2.*present: \\[1, 3\\]"):
        mk.select_label(vol, 2)
    with pytest.raises(InputError, match="empty mask"):
        mk.select_label(nifti.Volume(np.zeros((4, 4, 4)), np.eye(4), None, "e.nii"))


def test_preprocess_components_holes_border():
    m = _slab_mask()
    m[15, 16, 10] = False                          # a hole
    small = np.zeros_like(m)
    small[1:3, 1:3, 1:3] = True                    # a small separate piece (< 50 %)
    prep = mk.preprocess_mask(m | small, (1.0, 1.0, 1.0), "s.nii")
    assert prep.n_components == 2 and prep.dropped_voxels == 8
    assert prep.mask[15, 16, 10] and not prep.mask[1, 1, 1]
    assert "kept the largest" in prep.warnings[0]
    # Two pieces of similar size: refused, the message says so.
    twin = np.zeros((40, 20, 20), bool)
    twin[3:17, 3:17, 5:12] = True
    twin[22:35, 3:17, 5:12] = True
    with pytest.raises(InputError, match="similar size"):
        mk.preprocess_mask(twin, (1.0, 1.0, 1.0), "t.nii")
    # A small field-of-view cut is kept, with the cut measured; a deep one is refused.
    edge = _slab_mask()
    edge[0, 10, 10] = True
    edge[1:6, 10, 10] = True
    prep = mk.preprocess_mask(edge, (1.0, 1.0, 1.0), "b.nii")
    assert prep.cut["voxels"] == 1 and prep.cut["area_mm2"] == 1.0
    assert any("field of view" in w for w in prep.warnings)
    half = _slab_mask()
    lo = np.argwhere(half).min(0)
    with pytest.raises(InputError, match="cut off by the field of view"):
        mk.preprocess_mask(half[lo[0] + 1:lo[0] + 2], (1.0, 1.0, 1.0), "h.nii")


def test_fov_cut_area_matches_hand_count():
    # A 10 x 10 x 4 box of 1 x 1 x 2 mm voxels against the x = 0 face: the cut is its
    # 10 x 4 voxel faces of 1 x 2 mm = 80 mm^2 of a 520 mm^2 voxel-face surface.
    m = np.zeros((20, 20, 10), bool)
    m[0:10, 5:15, 3:7] = True
    cut = mk.fov_cut(m, (1.0, 1.0, 2.0))
    assert cut == {"voxels": 40, "area_mm2": 80.0, "share": pytest.approx(80.0 / 520.0)}
    m[0] = False
    assert mk.fov_cut(m, (1.0, 1.0, 2.0))["voxels"] == 0
    tiny = np.zeros((10, 10, 10), bool)
    tiny[4:6, 4:6, 4:6] = True
    with pytest.raises(InputError, match="too small"):
        mk.preprocess_mask(tiny, (1.0, 1.0, 1.0), "tiny.nii")


def test_half_height_from_edt_uses_voxel_sizes():
    m = _slab_mask(shape=(60, 60, 24), z=(4, 20))   # 16 voxels thick
    h1 = mk.half_height_from_mask(m, (1.0, 1.0, 1.0))
    h2 = mk.half_height_from_mask(m, (1.0, 1.0, 0.5))
    assert 7.0 <= h1 <= 9.0
    assert h2 == pytest.approx(h1 / 2, rel=0.1)


@pytest.mark.parametrize("flip", [False, True])
def test_surface_world_coordinates_and_outward_winding(flip):
    ph = make_phantom(semi_axes=(30.0, 22.0), half_thickness=7.0)
    seg, aff = ph["seg"], ph["affine"]
    if flip:                                    # mirrored voxel axes: det(affine) < 0
        seg, _, _, aff = reorient(seg, ph["image"], ph["w"], aff, perm=[2, 0, 1], flip=[1])
        assert np.linalg.det(aff[:3, :3]) < 0
    zooms = nifti.voxel_sizes(aff)
    prep = mk.preprocess_mask(seg > 0, zooms)
    v, f = surface.extract_surface(prep.field, aff)
    v, f = surface.clean_surface(v, f)
    import trimesh
    mesh = trimesh.Trimesh(v, f, process=False)
    assert mesh.is_watertight
    assert mesh.volume > 0                                       # outward normals
    mask_vol = seg.sum() * np.prod(zooms)
    assert mesh.volume == pytest.approx(mask_vol, rel=0.12)     # surface at the mask boundary
    # In world coordinates: the surface hugs the phantom's true faces |w| = h.
    from conftest import bowl_coords
    _, _, w = bowl_coords(v, ph["radius"])
    assert np.percentile(np.abs(w), 99) < ph["h"] + 0.6 * zooms.max()


def test_save_and_load_mesh_round_trip(tmp_path):
    from torch_flatten.meshing import mesh_mask
    from torch_flatten.mesh import TetMesh
    ph = make_phantom(semi_axes=(30.0, 22.0), half_thickness=7.0)
    prep = mk.preprocess_mask(ph["seg"] > 0, nifti.voxel_sizes(ph["affine"]))
    verts, tets, _ = mesh_mask(prep.mask, ph["affine"], target_tets=800)
    m = TetMesh(verts, tets)
    path = tmp_path / "sub" / "mesh.npz"
    path.parent.mkdir()
    mesh_io.save_mesh(path, m.verts, m.tets)
    v2, t2 = mesh_io.load_mesh(path)
    np.testing.assert_array_equal(v2, m.verts)
    np.testing.assert_array_equal(t2, m.tets)
    with pytest.raises(InputError, match="does not exist"):
        mesh_io.load_mesh(tmp_path / "none.npz")
    np.savez(tmp_path / "bad.npz", points=v2)
    with pytest.raises(InputError, match="verts"):
        mesh_io.load_mesh(tmp_path / "bad.npz")


# ---- label choice: probability maps, thresholds, merged labels ---------------------------
def _prob_volume():
    data = np.zeros((8, 8, 8), np.float32)
    data[2:6, 2:6, 2:6] = 0.3
    data[3:5, 3:5, 3:5] = 0.9
    return nifti.Volume(data, np.eye(4), None, "prob.nii.gz")


def test_probability_map_needs_a_threshold():
    vol = _prob_volume()
    with pytest.raises(InputError, match=r"not all integers \(e\.g\. 0\.3, range \[0, 0\.9\]\): "
                                            r"it looks like a probability map; pass --threshold T") as e:
        mk.select_label(vol)
    assert e.value.path == "prob.nii.gz"
    with pytest.raises(InputError, match="probability map"):
        mk.select_label(vol, 1)
    assert mk.select_label(vol, threshold=0.5).sum() == 8
    assert mk.select_label(vol, threshold=0.3).sum() == 64          # voxels >= T
    with pytest.raises(InputError, match=r"empty mask: .*>= 0\.95"):
        mk.select_label(vol, threshold=0.95)
    # A float labelmap of whole numbers is still a labelmap.
    whole = nifti.Volume(np.round(vol.data * 2), np.eye(4), None, "f.nii")
    assert mk.select_label(whole, 2).sum() == 8


def test_threshold_arguments():
    from torch_flatten.errors import ArgumentError
    vol = _prob_volume()
    with pytest.raises(ArgumentError, match="not both") as e:
        mk.select_label(vol, 1, threshold=0.5)
    assert e.value.name == "threshold"
    for bad in (0, -0.5, float("nan"), float("inf"), "x", True):
        with pytest.raises(ArgumentError, match=r"finite number > 0"):
            mk.select_label(vol, threshold=bad)


def test_merged_labels_are_noted():
    data = np.zeros((8, 8, 8), np.int16)
    data[2:4, 2:4, 2:4] = 3
    data[5:7, 5:7, 5:7] = 1
    data[0, 0, 0] = 2
    vol = nifti.Volume(data, np.eye(4), None, "seg.nii")
    notes = []
    assert mk.select_label(vol, notes=notes).sum() == 17
    assert notes == ["merged labels [1, 2, 3] (no --label given)"]
    notes = []
    mk.select_label(vol, 3, notes=notes)
    mk.select_label(nifti.Volume((data == 3).astype(np.uint8), np.eye(4), None, "b.nii"), notes=notes)
    assert notes == []                              # one label chosen / only one present
    mk.select_label(vol)                            # notes are optional


# ---- formats: every volume nibabel reads ------------------------------------------------
def test_mgz_and_analyze_are_read(tmp_path):
    import nibabel as nib
    aff = np.array([[0, 0, 2.0, -10], [-1.5, 0, 0, 5], [0, 3.0, 0, 1], [0, 0, 0, 1]])
    data = _slab_mask().astype(np.int32) * 2
    path = str(tmp_path / "seg.mgz")
    nib.save(nib.MGHImage(data, aff), path)
    vol = nifti.load_segmentation(path)
    np.testing.assert_array_equal(vol.data, data)
    np.testing.assert_allclose(vol.affine, aff, atol=1e-5)
    np.testing.assert_allclose(vol.zooms, [1.5, 3.0, 2.0], atol=1e-5)
    img = str(tmp_path / "bold.mgz")
    nib.save(nib.MGHImage(np.random.rand(*data.shape, 2).astype(np.float32), aff), img)
    assert nifti.load_image(img, vol).n_frames == 2
    ana = str(tmp_path / "seg.img")
    nib.save(nib.AnalyzeImage(data.astype(np.int16), np.diag([2.0, 2.0, 3.0, 1.0])), ana)
    assert nifti.load_segmentation(ana).data.sum() == data.sum()


def test_non_volume_files_refused(tmp_path):
    import nibabel as nib
    gii = str(tmp_path / "surf.gii")
    arr = nib.gifti.GiftiDataArray(np.zeros((4, 3), np.float32), intent="NIFTI_INTENT_POINTSET")
    nib.save(nib.GiftiImage(darrays=[arr]), gii)
    with pytest.raises(InputError, match=r"not a volume image: nibabel read it as GiftiImage"):
        nifti.load_segmentation(gii)
    junk = tmp_path / "seg.mgz"
    junk.write_bytes(b"\x00\x01garbage" * 10)
    with pytest.raises(InputError, match=r"not a readable NIfTI/MGH/Analyze image file"):
        nifti.load_segmentation(junk)


# ---- meshes through meshio --------------------------------------------------------------
def test_load_mesh_vtu_without_pyvista(tmp_path, monkeypatch):
    import sys

    import meshio
    from torch_flatten.phantoms import curved_slab_mesh
    v, t, _ = curved_slab_mesh(shape="flat", semi_axes=(15.0, 10.0), spacing=5.0, layers=1)
    path = str(tmp_path / "m.vtu")
    meshio.write(path, meshio.Mesh(v, [("triangle", t[:3, :3]), ("tetra", t[:5]),
                                       ("tetra", t[5:])]))
    monkeypatch.setitem(sys.modules, "pyvista", None)     # not needed (import fails)
    v2, t2 = mesh_io.load_mesh(path)
    np.testing.assert_allclose(v2, v)
    np.testing.assert_array_equal(t2, t)
    assert t2.dtype == np.int64
    tri = str(tmp_path / "surface.vtu")
    meshio.write(tri, meshio.Mesh(v, [("triangle", t[:, :3])]))
    with pytest.raises(InputError, match=r"holds no tetrahedra \(cells: \['triangle'\]\)"):
        mesh_io.load_mesh(tri)
    junk = tmp_path / "junk.vtu"
    junk.write_bytes(b"<VTKFile nonsense")
    with pytest.raises(InputError, match="could not read the mesh"):
        mesh_io.load_mesh(junk)


def test_load_mesh_npz_refuses_fractional_indices(tmp_path):
    from torch_flatten.phantoms import curved_slab_mesh
    v, t, _ = curved_slab_mesh(shape="flat", semi_axes=(15.0, 10.0), spacing=5.0, layers=1)
    np.savez(tmp_path / "frac.npz", verts=v, tets=t + 0.5)
    with pytest.raises(InputError, match="tet indices are not integers"):
        mesh_io.load_mesh(tmp_path / "frac.npz")
    np.savez(tmp_path / "whole.npz", verts=v, tets=t.astype(np.float64))
    np.testing.assert_array_equal(mesh_io.load_mesh(tmp_path / "whole.npz")[1], t)
    bad = v.copy()
    bad[2, 1] = np.nan
    np.savez(tmp_path / "nan.npz", verts=bad, tets=t)
    with pytest.raises(InputError, match="1 mesh vertices have NaN/inf"):
        mesh_io.load_mesh(tmp_path / "nan.npz")
