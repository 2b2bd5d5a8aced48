"""End to end: synthetic curved placenta NIfTI -> flatten_subject -> the outputs of
docs/outputs.md.

One module-scoped run (4D image on an oblique, anisotropic grid) is shared by most tests;
a second run writes the same phantom on permuted and mirrored voxel axes (det < 0).
"""
import json
import os

import nibabel as nib
import numpy as np
import pytest
import torch

from conftest import TEST_TETS, make_phantom, save_nifti
import torch_flatten
from torch_flatten import pipeline, resample
from torch_flatten.pipeline import flatten_subject

# Every test here runs, or reads, a whole pipeline run (meshing, solve, outputs).
pytestmark = pytest.mark.slow

PHANTOM = dict(zooms=(3.0, 3.0, 4.0), semi_axes=(80.0, 60.0), half_thickness=10.0,
               radius=130.0)
SOLVER = {"max_iter": 150}


def _write(tmp, ph, name):
    d = tmp / name
    d.mkdir()
    seg = save_nifti(d / "seg.nii.gz", ph["seg"], ph["affine"])
    img = save_nifti(d / "image.nii.gz", ph["image"], ph["affine"])
    return seg, img


@pytest.fixture(scope="module")
def run_a(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("pipeline_a")
    ph = make_phantom(frames=2, **PHANTOM)
    seg, img = _write(tmp, ph, "in")
    stages = []
    out = flatten_subject(seg, img, tmp / "out", target_tets=TEST_TETS, solver_options=SOLVER,
                          progress=lambda s, t, m: stages.append(s))
    return {"ph": ph, "seg": seg, "img": img, "out": out, "dir": str(tmp / "out"),
            "stages": stages, "tmp": tmp}


@pytest.fixture(scope="module")
def run_b(tmp_path_factory):
    """The same phantom on permuted / mirrored axes (det(affine) < 0), 3D image."""
    tmp = tmp_path_factory.mktemp("pipeline_b")
    ph = make_phantom(perm=[1, 2, 0], flip=[0], **PHANTOM)
    assert np.linalg.det(ph["affine"][:3, :3]) < 0
    seg, img = _write(tmp, ph, "in")
    out = flatten_subject(seg, img, tmp / "out", target_tets=TEST_TETS, solver_options=SOLVER)
    return {"ph": ph, "out": out, "dir": str(tmp / "out")}


def _load(d, name):
    img = nib.load(os.path.join(d, name))
    return np.asarray(img.dataobj), img.affine


def test_outputs_and_metrics(run_a):
    d = run_a["dir"]
    assert sorted(os.listdir(d)) == sorted(pipeline.OUTPUT_FILES)
    m = json.load(open(os.path.join(d, "metrics.json")))
    # The marker that lets --force recognise a previous result.
    assert m["torch_flatten"] == {"version": torch_flatten.__version__, "kind": "subject"}
    assert m["inputs"]["threshold"] is None
    for key in ("template_distance_vox", "distortion_above_min", "log2_detJ", "log2_edge_ratio",
                "flipped_tets", "iterations", "converged", "grad_norm", "h_mm", "n_verts",
                "n_tets", "backend", "seconds"):
        assert key in m, key
    assert m["flipped_tets"] == 0
    for k in ("load", "mask", "surface", "tets", "labels", "solve", "resample", "write",
              "mesh", "total"):
        assert m["seconds"][k] >= 0
    assert m["seconds"]["total"] >= m["seconds"]["solve"]
    assert run_a["stages"] == ["load", "mask", "surface", "tets", "labels", "solve",
                               "resample", "write"]
    assert abs(m["h_mm"] - run_a["ph"]["h"]) < 1.5
    assert 0.5 * TEST_TETS < m["n_tets"] < 2.5 * TEST_TETS
    # Grids: template isotropic at the smallest voxel size; coords on the input grid.
    fi, taff = _load(d, "flat_image.nii.gz")
    fm, taff2 = _load(d, "flat_mask.nii.gz")
    fl, _ = _load(d, "flat_labels.nii.gz")
    co, caff = _load(d, "coords.nii.gz")
    np.testing.assert_allclose(taff, taff2)
    np.testing.assert_allclose(np.diag(taff)[:3], 3.0)
    np.testing.assert_allclose(caff, run_a["ph"]["affine"], atol=1e-5)
    assert fi.dtype == np.float32 and fi.shape == fm.shape + (2,)
    assert co.dtype == np.float32 and co.shape == run_a["ph"]["seg"].shape + (3,)
    inside = fm > 0
    assert np.all(fi[~inside] == 0)
    assert set(np.unique(fl[inside])) <= {1, 2, 3, 4} and np.all(fl[~inside] == 0)
    assert {1, 2, 4} <= set(np.unique(fl[inside]))
    seg = run_a["ph"]["seg"] > 0
    assert np.isfinite(co[seg]).all() and np.isnan(co[~seg]).all()
    # .vtu meshes carry labels and per-tet distortion.
    import pyvista as pv
    for name in ("mesh_original.vtu", "mesh_flat.vtu"):
        g = pv.read(os.path.join(d, name))
        assert g.n_cells == m["n_tets"] and g.n_points == m["n_verts"]
        assert "labels" in g.point_data and "distortion" in g.cell_data
        assert "log2_detJ" in g.cell_data


def test_round_trip_coords_then_forward(run_a):
    """coords (input -> template) composed with the forward resampling (template image
    sampled at those coordinates) returns the original intensities."""
    d, ph = run_a["dir"], run_a["ph"]
    fi, taff = _load(d, "flat_image.nii.gz")
    co, _ = _load(d, "coords.nii.gz")
    seg = ph["seg"] > 0
    fm, _ = _load(d, "flat_mask.nii.gz")
    vox = resample.world_to_voxel(torch.as_tensor(co[seg].astype(np.float64)), taff)
    back = resample.sample_linear(fi[..., 0], vox, mask=fm > 0).numpy()
    orig = ph["image"][..., 0][seg]
    r = np.corrcoef(back, orig)[0, 1]
    assert r > 0.99, r
    # Segmentation voxels that lie outside the meshed surface map by extrapolation, up to
    # a voxel or so past the flat mask; none may come back empty.
    assert np.all(back > 0), int((back <= 0).sum())
    plain = resample.sample_linear(fi[..., 0], vox).numpy()  # blends with the zeros outside
    assert np.corrcoef(plain, orig)[0, 1] < r
    # map_to_original with order=1 is the same operation, in one call.
    back2 = resample.map_to_original(d, fi[..., 0], order=1, template_affine=taff)
    np.testing.assert_allclose(back2[seg], back, atol=1e-4)


def test_flat_labels_map_back_to_the_right_faces(run_a, tmp_path):
    d, ph = run_a["dir"], run_a["ph"]
    out = tmp_path / "labels_back.nii.gz"
    lab = resample.map_to_original(d, os.path.join(d, "flat_labels.nii.gz"), order=0,
                                   out_path=out)
    img = nib.load(out)
    np.testing.assert_allclose(img.affine, ph["affine"], atol=1e-5)
    np.testing.assert_array_equal(np.asarray(img.dataobj), lab)
    w = ph["w"]
    seg = ph["seg"] > 0
    assert np.all(lab[~seg] == 0)
    fetal, maternal = (lab == 1) & seg, (lab == 2) & seg
    assert fetal.sum() > 50 and maternal.sum() > 50
    assert np.mean(w[fetal] > 0) > 0.9             # fetal labels land on the fetal face
    assert np.mean(w[maternal] < 0) > 0.9
    assert np.median(w[fetal]) > 0.4 * ph["h"] and np.median(w[maternal]) < -0.4 * ph["h"]


def test_ramp_through_thickness_becomes_ramp_along_template_z(run_a):
    d, ph = run_a["dir"], run_a["ph"]
    fi, taff = _load(d, "flat_image.nii.gz")
    fm, _ = _load(d, "flat_mask.nii.gz")
    co, _ = _load(d, "coords.nii.gz")
    seg = ph["seg"] > 0
    # Every input voxel's template height follows its true height in the placenta.
    assert np.corrcoef(co[seg][:, 2], ph["w"][seg])[0, 1] > 0.9
    # The flattened image: mean intensity per template z slice rises with z.
    inside = fm > 0
    ks = np.nonzero(inside)[2]
    z = taff[2, 3] + taff[2, 2] * ks
    vals = fi[..., 0][inside]
    assert np.corrcoef(z, vals)[0, 1] > 0.8
    prof = [vals[ks == k].mean() for k in np.unique(ks) if (ks == k).sum() >= 30]
    assert np.corrcoef(np.arange(len(prof)), prof)[0, 1] > 0.9


def test_4d_every_frame_same_map(run_a):
    fi, _ = _load(run_a["dir"], "flat_image.nii.gz")
    fm, _ = _load(run_a["dir"], "flat_mask.nii.gz")
    inside = fm > 0
    # Frame 1 = 1.1 * frame 0 + 5 voxel for voxel in the input, so also after a linear map.
    np.testing.assert_allclose(fi[..., 1][inside], 1.1 * fi[..., 0][inside] + 5.0, rtol=1e-5,
                               atol=1e-3)


def test_same_phantom_in_two_orientations(run_a, run_b):
    ma, mb = run_a["out"]["metrics"], run_b["out"]["metrics"]
    assert ma["mask"]["voxels"] == mb["mask"]["voxels"]
    # The distance-transform start of h is exact; the fitted h depends on the mesh.
    assert ma["h_start_mm"] == pytest.approx(mb["h_start_mm"], rel=1e-6)
    assert ma["h_mm"] == pytest.approx(mb["h_mm"], rel=0.02)
    assert mb["flipped_tets"] == 0
    assert abs(ma["distortion_above_min"] - mb["distortion_above_min"]) < 0.25
    assert abs(ma["template_distance_vox"]["median"] - mb["template_distance_vox"]["median"]) < 1.0
    fa, aa = _load(run_a["dir"], "flat_image.nii.gz")
    fb, ab = _load(run_b["dir"], "flat_image.nii.gz")
    ka, kb = _load(run_a["dir"], "flat_mask.nii.gz")[0] > 0, _load(run_b["dir"], "flat_mask.nii.gz")[0] > 0
    assert abs(ka.sum() - kb.sum()) < 0.1 * ka.sum()
    va, vb = fa[..., 0][ka], fb[kb]
    assert abs(va.mean() - vb.mean()) < 2.0
    hist_a = np.histogram(va, bins=12, range=(50, 150))[0] / len(va)
    hist_b = np.histogram(vb, bins=12, range=(50, 150))[0] / len(vb)
    assert np.abs(hist_a - hist_b).sum() < 0.25
    # Mean intensity profile along template z (orientation invariant: in-plane rotation).
    def profile(f, k, aff):
        z = aff[2, 3] + aff[2, 2] * np.nonzero(k)[2]
        bins = np.arange(-12.0, 13.0, 4.0)
        idx = np.digitize(z, bins)
        return np.array([f[k][idx == i].mean() for i in range(1, len(bins))])
    pa, pb = profile(fa[..., 0], ka, aa), profile(fb, kb, ab)
    assert np.nanmax(np.abs(pa - pb)) < 8.0, (pa, pb)
    # Template z of input voxels agrees voxel for voxel (same world voxels, re-indexed).
    ca, _ = _load(run_a["dir"], "coords.nii.gz")
    cb, _ = _load(run_b["dir"], "coords.nii.gz")
    seg = run_a["ph"]["seg"] > 0
    za = ca[..., 2][seg]
    from conftest import reorient
    _, _, zb_on_b, _ = reorient(run_a["ph"]["seg"], run_a["ph"]["image"], ca[..., 2],
                                run_a["ph"]["affine"], perm=[1, 2, 0], flip=[0])
    # zb_on_b is run A's z on run B's axes; compare with run B's own.
    sb = run_b["ph"]["seg"] > 0
    assert np.corrcoef(zb_on_b[sb], cb[..., 2][sb])[0, 1] > 0.9
    assert len(za) == sb.sum()


def test_rerun_on_saved_mesh_is_deterministic(run_a, tmp_path):
    mesh = os.path.join(run_a["dir"], "mesh.npz")
    outs = []
    for name in ("r1", "r2"):
        outs.append(flatten_subject(run_a["seg"], run_a["img"], tmp_path / name, mesh=mesh,
                                    solver_options={"max_iter": 20}, preview=False))
    assert outs[0]["metrics"]["mesh"]["source"].startswith("file:")
    assert outs[0]["metrics"]["n_tets"] == run_a["out"]["metrics"]["n_tets"]
    for name in ("flat_image.nii.gz", "coords.nii.gz", "flat_labels.nii.gz"):
        a, _ = _load(tmp_path / "r1", name)
        b, _ = _load(tmp_path / "r2", name)
        np.testing.assert_array_equal(a, b)
    va, ta = np.load(tmp_path / "r1" / "mesh.npz")["verts"], np.load(tmp_path / "r1" / "mesh.npz")["tets"]
    z = np.load(mesh)
    np.testing.assert_array_equal(va, z["verts"])
    np.testing.assert_array_equal(ta, z["tets"])


def test_flat_image_has_no_background_at_the_surface(run_a, tmp_path):
    """An image constant over the placenta and far off outside it: every flat voxel,
    the surface ones included, gets the placenta value (the interpolation stays inside
    the segmentation)."""
    seg = run_a["ph"]["seg"] > 0
    img = save_nifti(tmp_path / "const.nii.gz", np.where(seg, 1.0, -3.0).astype(np.float32),
                     run_a["ph"]["affine"])
    out = tmp_path / "o"
    flatten_subject(run_a["seg"], img, out, mesh=os.path.join(run_a["dir"], "mesh.npz"),
                    solver_options={"max_iter": 5}, preview=False)
    fi, _ = _load(out, "flat_image.nii.gz")
    fm, _ = _load(out, "flat_mask.nii.gz")
    inside = fm > 0
    assert inside.sum() > 100
    np.testing.assert_allclose(fi[inside], 1.0, rtol=0, atol=1e-5)


@pytest.mark.slow
def test_output_folder_rules_and_nothing_half_written(run_a, tmp_path, monkeypatch):
    mesh = os.path.join(run_a["dir"], "mesh.npz")
    out = tmp_path / "o"
    out.mkdir()
    (out / "old.txt").write_text("x")
    from torch_flatten.outputs import OutputDirError
    with pytest.raises(OutputDirError, match="not empty"):
        flatten_subject(run_a["seg"], None, out, mesh=mesh, solver_options={"max_iter": 5})
    # force does not replace a folder that is not a previous result.
    with pytest.raises(OutputDirError, match=r"not torch_flatten outputs \(old.txt\)"):
        flatten_subject(run_a["seg"], None, out, mesh=mesh, force=True,
                        solver_options={"max_iter": 5})
    assert os.listdir(out) == ["old.txt"]
    (out / "old.txt").unlink()
    # No image: the cleaned mask is resampled as flat_image.
    res = flatten_subject(run_a["seg"], None, out, mesh=mesh, solver_options={"max_iter": 5})
    fi, _ = _load(out, "flat_image.nii.gz")
    assert fi.ndim == 3 and 0.0 <= fi.min() and fi.max() <= 1.0 + 1e-6
    assert res["metrics"]["inputs"]["image"] is None
    before = {n: os.path.getmtime(out / n) for n in os.listdir(out)}
    # A failure while writing leaves the old result as it was and no partial folder.
    import torch_flatten.pipeline as pl

    def boom(*a, **k):
        raise RuntimeError("disk full")
    monkeypatch.setattr(pl, "write_preview", boom)
    with pytest.raises(RuntimeError, match="disk full"):
        flatten_subject(run_a["seg"], None, out, mesh=mesh, force=True,
                        solver_options={"max_iter": 5})
    assert {n: os.path.getmtime(out / n) for n in os.listdir(out)} == before
    assert sorted(os.listdir(tmp_path)) == ["o"]
    monkeypatch.undo()
    # With force a previous result is replaced.
    flatten_subject(run_a["seg"], run_a["img"], out, mesh=mesh, force=True,
                    solver_options={"max_iter": 5}, preview=False)
    assert sorted(os.listdir(out)) == sorted(f for f in pipeline.OUTPUT_FILES
                                             if f not in ("preview.png", "sides.png"))
    assert sorted(os.listdir(tmp_path)) == ["o"]
    # finish_subject applies the same rules: never over the folder of an input.
    prep = pipeline.prepare_subject(run_a["seg"], None, mesh=os.path.join(out, "mesh.npz"))
    res = torch_flatten.flatten_mesh(**{k: v for k, v in prep.solver_input().items()},
                                     max_iter=2)
    with pytest.raises(OutputDirError, match="it holds the input mesh"):
        pipeline.finish_subject(prep, res, out, force=True)
    assert "mesh.npz" in os.listdir(out)


def test_progress_start_events_and_the_old_callback(run_a, tmp_path):
    """A callback with an ``event`` keyword hears each stage start and end, in order; a
    3-argument callback still hears only the ends (run_a's)."""
    events = []
    flatten_subject(run_a["seg"], None, tmp_path / "o", mesh=os.path.join(run_a["dir"], "mesh.npz"),
                    solver_options={"max_iter": 2}, preview=False,
                    progress=lambda s, t, m, event="end": events.append((event, s)))
    assert events == [("start", "load"), ("end", "load"), ("start", "mask"), ("end", "mask"),
                      ("start", "tets"), ("end", "tets"), ("start", "solve"),
                      ("end", "labels"), ("end", "solve"), ("start", "resample"),
                      ("end", "resample"), ("start", "write"), ("end", "write")]


def test_flat_placenta_side_choice_is_flagged_ambiguous(tmp_path):
    """A flat disc's sides reach the convex hull equally: the run warns, says how to
    turn the result over, and records the vote in metrics.json."""
    ph = make_phantom(zooms=(3.0, 3.0, 3.0), semi_axes=(40.0, 30.0), half_thickness=7.0,
                      radius=1e5)
    seg, _ = _write(tmp_path, ph, "in")
    with pytest.warns(UserWarning, match="ambiguous"):
        out = flatten_subject(seg, None, tmp_path / "out", target_tets=TEST_TETS,
                              solver_options={"max_iter": 5}, preview=False)
    m = out["metrics"]
    assert m["sides"]["ambiguous"] and not m["sides"]["swapped"]
    assert abs(m["sides"]["margin"]) < 0.2
    hint = [w for w in m["warnings"] if "ambiguous" in w and "--swap-sides" in w]
    assert len(hint) == 1
    # Without an image to settle it, an ambiguous vote makes the result suspect.
    assert m["status"] == "suspect" and "side_margin_min" in m["qc"]["failed"]
    assert f"torch-flatten {seg} --out {tmp_path / 'out'}_swapped --swap-sides --mesh " \
        f"{tmp_path / 'out' / 'mesh.npz'}" in hint[0]


def test_threshold_selects_a_probability_map(run_a, tmp_path):
    """``threshold`` reaches mask.select_label: a probability map cut at T."""
    from torch_flatten.errors import InputError

    seg = run_a["ph"]["seg"] > 0
    prob = np.where(seg, 0.8, 0.1).astype(np.float32)
    prob[tuple(np.argwhere(seg)[:40].T)] = 0.3          # a few low-probability voxels
    path = save_nifti(tmp_path / "prob.nii.gz", prob, run_a["ph"]["affine"])
    mesh = os.path.join(run_a["dir"], "mesh.npz")
    prep = pipeline.prepare_subject(path, mesh=mesh, threshold=0.5)
    assert prep.threshold == 0.5 and prep.raw_voxels == int((prob >= 0.5).sum())
    with pytest.raises(InputError, match="--threshold"):
        pipeline.prepare_subject(path, mesh=mesh)
