"""``torch-flatten unflatten`` on real result folders, and the template grid spacing option.

Mapping a template volume back must give every voxel of the cleaned mask (finite
coords.nii.gz) a value: the rim voxels of the segmentation map to template points between
the flat mask's outermost voxels and the zeros outside it.
"""
import json

import nibabel as nib
import numpy as np
import pytest
from scipy.spatial import cKDTree

from torch_flatten.cli import build_parser, main
from torch_flatten.phantoms import make_phantom, write_phantom


@pytest.fixture(scope="module")
def results(tmp_path_factory):
    """Result folders: a 3 mm phantom, a 2x2x4 mm one, and the 3 mm one on a 1.5 mm
    template grid (same mesh, so the same flat map)."""
    root = tmp_path_factory.mktemp("unflatten")
    out = {}
    for name, vox in (("iso3", 3.0), ("aniso", (2.0, 2.0, 4.0))):
        p = write_phantom(make_phantom("bowl", seed=1, scale=0.6, voxel_size=vox),
                          root / f"in_{name}", "s1")
        d = root / name
        assert main([p["seg"], "--out", str(d), "--tets", "1500", "--no-preview",
                     "--quiet"]) == 0
        out[name] = (d, p["seg"])
    d3, seg3 = out["iso3"]
    d = root / "fine"
    assert main([seg3, "--out", str(d), "--mesh", str(d3 / "mesh.npz"), "--template-voxel",
                 "1.5", "--no-preview", "--quiet"]) == 0
    out["fine"] = (d, seg3)
    return out


def _load(path):
    img = nib.load(str(path))
    return np.asarray(img.dataobj), img.affine


def _unflatten(d, volume, out, capsys, *extra):
    rc = main(["unflatten", str(d), str(volume), "--out", str(out), *extra])
    cap = capsys.readouterr()
    assert rc == 0, cap.err
    return _load(out)[0], cap


@pytest.mark.slow
@pytest.mark.parametrize("name", ["iso3", "aniso", "fine"])
def test_unflatten_restores_every_mask_voxel_with_its_label(results, name, tmp_path, capsys):
    d, seg_path = results[name]
    coords, in_aff = _load(d / "coords.nii.gz")
    mask = np.isfinite(coords).all(-1)
    seg = _load(seg_path)[0] > 0
    assert mask.sum() > 0.9 * seg.sum() and not (mask & ~seg).any()
    labels, taff = _load(d / "flat_labels.nii.gz")
    flat_mask, _ = _load(d / "flat_mask.nii.gz")
    back, cap = _unflatten(d, d / "flat_labels.nii.gz", tmp_path / "lab.nii.gz", capsys)
    assert back.dtype == np.uint8 and back.shape == mask.shape
    assert np.all(back[~mask] == 0)
    # The label each mask voxel should get: that of the non-zero flat voxel nearest its
    # template coordinates (in template mm).
    nz = np.stack(np.nonzero(labels), 1)
    _, idx = cKDTree(nz @ taff[:3, :3].T + taff[:3, 3]).query(coords[mask].astype(float))
    expect = labels[tuple(nz[idx].T)]
    assert np.mean(back[mask] > 0) >= 0.99
    assert np.mean(back[mask] == expect) >= 0.99
    # Every label comes back somewhere, on at least a few voxels.
    assert all((back[mask] == v).sum() > 10 for v in (1, 2, 4))
    # flat_mask back: 1 on the mask (nearest), and through trilinear as a float volume.
    m0, _ = _unflatten(d, d / "flat_mask.nii.gz", tmp_path / "m0.nii.gz", capsys)
    assert np.mean(m0[mask] == 1) >= 0.99 and np.all(m0[~mask] == 0)
    fpath = tmp_path / "mask_float.nii.gz"
    nib.save(nib.Nifti1Image(flat_mask.astype(np.float32), taff), str(fpath))
    m1, cap = _unflatten(d, fpath, tmp_path / "m1.nii.gz", capsys)
    assert "(order 1)" in cap.out and m1.dtype == np.float32
    assert np.mean(np.abs(m1[mask] - 1.0) < 1e-5) >= 0.99
    # A volume on another grid (cropped by one slice) is sampled plainly, with a warning.
    crop = tmp_path / "crop.nii.gz"
    shifted = taff.copy()
    shifted[:3, 3] += taff[:3, 0]
    nib.save(nib.Nifti1Image(labels[1:], shifted), str(crop))
    _, cap = _unflatten(d, crop, tmp_path / "c.nii.gz", capsys)
    assert "torch-flatten: warning:" in cap.err and "not on the result's template grid" in cap.err


@pytest.mark.slow
def test_template_voxel_sets_the_template_grid_spacing(results):
    d3, d15 = results["iso3"][0], results["fine"][0]
    m3 = json.load(open(d3 / "metrics.json"))
    m15 = json.load(open(d15 / "metrics.json"))
    assert m3["template"]["spacing_mm"] == 3.0 and m15["template"]["spacing_mm"] == 1.5
    for name in ("flat_mask.nii.gz", "flat_labels.nii.gz", "flat_image.nii.gz"):
        _, aff = _load(d15 / name)
        np.testing.assert_allclose(np.diag(aff)[:3], 1.5, atol=1e-6)
        np.testing.assert_allclose(aff[:3, :3], np.diag([1.5] * 3), atol=1e-6)
    np.testing.assert_allclose(m15["template"]["affine"], _load(d15 / "flat_mask.nii.gz")[1],
                               atol=1e-5)
    # The same mesh and solve, so the same flat mesh; slices through the thickness that
    # hold flat voxels: about its z extent / spacing, twice as many at 1.5 mm.
    import pyvista as pv
    assert m15["h_mm"] == pytest.approx(m3["h_mm"], rel=1e-6)
    z = pv.read(str(d15 / "mesh_flat.vtu")).points[:, 2]
    slices = {}
    for key, d, s in (("3", d3, 3.0), ("1.5", d15, 1.5)):
        fm, _ = _load(d / "flat_mask.nii.gz")
        slices[key] = int(np.any(fm, axis=(0, 1)).sum())
        assert abs(slices[key] - (z.max() - z.min()) / s) <= 1.0, (slices[key], np.ptp(z) / s)
    assert 1.6 <= slices["1.5"] / slices["3"] <= 2.5, slices
    assert m15["template"]["voxels_inside"] == pytest.approx(
        8 * m3["template"]["voxels_inside"], rel=0.25)


def test_template_voxel_option_and_its_alias():
    p = build_parser()
    assert p.parse_args(["s.nii.gz", "--out", "o"]).voxel_size is None
    assert p.parse_args(["s.nii.gz", "--out", "o", "--template-voxel", "1.5"]).voxel_size == 1.5
    assert p.parse_args(["s.nii.gz", "--out", "o", "--voxel-size", "2"]).voxel_size == 2.0
    assert "--template-voxel MM" in p.format_help()


@pytest.mark.parametrize("value", ["0", "-1.5", "nan", "inf", "fine"])
def test_template_voxel_rejects_bad_values(tmp_path, capsys, value):
    with pytest.raises(SystemExit) as ei:
        main(["s.nii.gz", "--out", str(tmp_path / "o"), "--template-voxel", value])
    assert ei.value.code == 2
    err = capsys.readouterr().err.splitlines()[-1]
    assert err.startswith("torch-flatten: error: argument --template-voxel: ")
    assert ("must be a finite number > 0" in err) or ("not a number" in err)
    assert not (tmp_path / "o").exists()
