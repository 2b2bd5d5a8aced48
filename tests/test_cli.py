"""The torch-flatten command line: success path, unflatten, and every bad input."""
import os
import subprocess
import sys

import numpy as np
import pytest
import torch

from conftest import make_phantom, save_nifti
from torch_flatten.cli import main

AFF = np.diag([2.0, 2.0, 3.0, 1.0])


def _blob(shape=(30, 30, 16), box=((6, 24), (6, 24), (5, 11))):
    m = np.zeros(shape, np.uint8)
    (a, b), (c, d), (e, f) = box
    m[a:b, c:d, e:f] = 1
    return m


@pytest.fixture(scope="module")
def small_run(tmp_path_factory):
    """A real CLI run on a small phantom (fast settings)."""
    tmp = tmp_path_factory.mktemp("cli")
    ph = make_phantom(zooms=(3.0, 3.0, 4.0), semi_axes=(50.0, 38.0), half_thickness=8.0,
                      radius=120.0)
    seg = save_nifti(tmp / "seg.nii.gz", ph["seg"], ph["affine"])
    img = save_nifti(tmp / "img.nii.gz", ph["image"], ph["affine"])
    return {"tmp": tmp, "seg": seg, "img": img, "ph": ph}


def test_cli_success_progress_and_summary(small_run, capsys):
    out = small_run["tmp"] / "out"
    rc = main([small_run["seg"], "--image", small_run["img"], "--out", str(out), "--tets", "1500",
               "--max-iter", "20", "--no-preview"])
    cap = capsys.readouterr()
    assert rc == 0, cap.err
    for stage in ("load", "mask", "surface", "tets", "labels", "solve", "resample", "write"):
        assert f"torch-flatten: {stage}" in cap.err
    assert "wrote" in cap.out and "template distance" in cap.out and "seconds" in cap.out
    assert len(cap.out.splitlines()) <= 24
    assert os.path.isfile(out / "metrics.json") and not os.path.exists(out / "preview.png")
    # Rerun on the saved mesh with --force, on a segmentation with a stray extra piece:
    # warned about (even with --quiet), the largest kept; no progress lines.
    seg2 = small_run["ph"]["seg"].copy()
    seg2[1:3, 1:3, 1:3] = 1
    seg2_path = save_nifti(small_run["tmp"] / "seg2.nii.gz", seg2, small_run["ph"]["affine"])
    rc = main([seg2_path, "--out", str(out), "--mesh", str(out / "mesh.npz"),
               "--max-iter", "5", "--force", "--quiet"])
    cap = capsys.readouterr()
    assert rc == 0
    assert "torch-flatten: warning:" in cap.err and "kept the largest" in cap.err
    assert "torch-flatten: solve" not in cap.err and "warning" in cap.out
    back = small_run["tmp"] / "labels_back.nii.gz"
    rc = main(["unflatten", str(out), str(out / "flat_labels.nii.gz"), "--out", str(back)])
    assert rc == 0 and back.exists()
    import nibabel as nib
    lab = np.asarray(nib.load(back).dataobj)
    assert lab.shape == small_run["ph"]["seg"].shape and set(np.unique(lab)) <= {0, 1, 2, 3, 4}
    rc = main(["unflatten", str(small_run["tmp"]), str(out / "flat_labels.nii.gz"),
               "--out", str(small_run["tmp"] / "x.nii.gz")])
    assert rc == 2 and "not a torch-flatten result folder" in capsys.readouterr().err
    rc = main(["unflatten", str(out), str(out / "flat_labels.nii.gz"), "--out", str(back)])
    assert rc == 2 and "exists" in capsys.readouterr().err
    # --swap-sides on the same mesh: the same labelling with fetal and maternal exchanged.
    out2 = small_run["tmp"] / "out_swapped"
    rc = main([small_run["seg"], "--out", str(out2), "--mesh", str(out / "mesh.npz"),
               "--max-iter", "5", "--swap-sides", "--quiet", "--no-preview"])
    cap = capsys.readouterr()
    assert rc == 0, cap.err
    assert "sides" in cap.out and "swapped by --swap-sides" in cap.out
    import json
    import pyvista as pv
    from torch_flatten.sides import swap_sides
    m1 = json.load(open(out / "metrics.json"))
    m2 = json.load(open(out2 / "metrics.json"))
    assert m1["sides"]["swapped"] is False and m2["sides"]["swapped"] is True
    assert m2["sides"]["maternal_hull_share"] == m1["sides"]["maternal_hull_share"]
    l1 = np.asarray(pv.read(out / "mesh_original.vtu").point_data["labels"])
    l2 = np.asarray(pv.read(out2 / "mesh_original.vtu").point_data["labels"])
    np.testing.assert_array_equal(l2, swap_sides(l1))


def _bad_cases(tmp):
    """(name, argv builder, path named in the message, problem fragment)."""
    cases = []
    good = save_nifti(tmp / "good.nii.gz", _blob(), AFF)
    cases.append(("missing", [str(tmp / "missing.nii.gz")], "missing.nii.gz", "does not exist"))
    txt = tmp / "notnifti.nii.gz"
    txt.write_bytes(b"hello, I am not an image\n" * 10)
    cases.append(("not nifti", [str(txt)], "notnifti.nii.gz", "not a readable NIfTI"))
    raw = tmp / "raw.nii"
    raw.write_bytes(os.urandom(400))
    cases.append(("garbage", [str(raw)], "raw.nii", "NIfTI"))
    blob = open(good, "rb").read()
    (tmp / "trunc.nii.gz").write_bytes(blob[: len(blob) // 2])     # unreadable data
    cases.append(("truncated", [str(tmp / "trunc.nii.gz")], "trunc.nii.gz",
                  "could not read the voxel data"))
    two = save_nifti(tmp / "twod.nii.gz", np.ones((20, 20), np.uint8), AFF)
    cases.append(("2D", [two], "twod.nii.gz", "2D"))
    img_grid = save_nifti(tmp / "img_grid.nii.gz", np.ones((30, 30, 17), np.float32), AFF)
    cases.append(("image grid", [good, "--image", img_grid], "img_grid.nii.gz", "grid"))
    aff2 = AFF.copy()
    aff2[:3, :3] = AFF[:3, :3] @ np.array([[0, 1, 0], [1, 0, 0], [0, 0, 1]])  # swapped axes
    img_aff = save_nifti(tmp / "img_aff.nii.gz", np.ones((30, 30, 16), np.float32), aff2)
    cases.append(("image affine", [good, "--image", img_aff], "img_aff.nii.gz", "affine"))
    nan = np.ones((30, 30, 16), np.float32)
    nan[10, 10, 8] = np.inf
    img_nan = save_nifti(tmp / "img_nan.nii.gz", nan, AFF)
    cases.append(("NaN image", [good, "--image", img_nan], "img_nan.nii.gz", "NaN/inf"))
    empty = save_nifti(tmp / "empty.nii.gz", np.zeros((30, 30, 16), np.uint8), AFF)
    cases.append(("empty", [empty], "empty.nii.gz", "empty mask"))
    cases.append(("absent label", [good, "--label", "7"], "good.nii.gz", "label 7"))
    border = _blob(box=((0, 24), (6, 24), (5, 11)))
    cases.append(("border", [save_nifti(tmp / "border.nii.gz", border, AFF)], "border.nii.gz",
                  "border"))
    twins = _blob(box=((3, 13), (6, 24), (5, 11))) | _blob(box=((16, 27), (6, 24), (5, 11)))
    cases.append(("twins", [save_nifti(tmp / "twins.nii.gz", twins, AFF)], "twins.nii.gz",
                  "similar size"))
    tiny = _blob(box=((10, 12), (10, 12), (7, 9)))
    cases.append(("tiny", [save_nifti(tmp / "tiny.nii.gz", tiny, AFF)], "tiny.nii.gz",
                  "too small"))
    cases.append(("mesh missing", [good, "--mesh", str(tmp / "nomesh.npz")], "nomesh.npz",
                  "does not exist"))
    far = tmp / "far.npz"
    np.savez(far, verts=np.random.rand(10, 3) + 1000.0, tets=np.array([[0, 1, 2, 3]]))
    cases.append(("mesh elsewhere", [good, "--mesh", str(far)], "far.npz", "does not lie on"))
    return cases


def test_bad_inputs_exit_2_with_message_and_write_nothing(tmp_path, capsys):
    for name, argv, path, problem in _bad_cases(tmp_path):
        out = tmp_path / f"out_{name.replace(' ', '_')}"
        rc = main(argv + ["--out", str(out), "--quiet"])
        err = capsys.readouterr().err
        assert rc == 2, (name, err)
        line = [ln for ln in err.splitlines() if ln.startswith("torch-flatten: error: ")]
        assert line, (name, err)
        assert path in line[0] and problem in line[0], (name, line[0])
        assert not out.exists(), name
    leftovers = [p for p in os.listdir(tmp_path) if p.startswith(".")]
    assert leftovers == []


def test_non_empty_output_and_device(tmp_path, capsys):
    good = save_nifti(tmp_path / "good.nii.gz", _blob(), AFF)
    out = tmp_path / "busy"
    out.mkdir()
    (out / "keep.txt").write_text("mine")
    rc = main([good, "--out", str(out)])
    err = capsys.readouterr().err
    assert rc == 2 and "busy: output folder is not empty" in err
    assert os.listdir(out) == ["keep.txt"]
    if not torch.cuda.is_available():
        rc = main([good, "--out", str(tmp_path / "o"), "--device", "cuda"])
        err = capsys.readouterr().err
        assert rc == 2 and "CUDA is not available" in err


def test_python_m_entry_point(tmp_path):
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(
        [os.path.dirname(os.path.dirname(os.path.abspath(__file__)))]
        + os.environ.get("PYTHONPATH", "").split(os.pathsep)))
    r = subprocess.run([sys.executable, "-m", "torch_flatten", str(tmp_path / "none.nii.gz"),
                        "--out", str(tmp_path / "o")], capture_output=True, text=True, env=env)
    assert r.returncode == 2
    assert r.stderr.strip().startswith("torch-flatten: error: ")
    assert "none.nii.gz: segmentation file does not exist" in r.stderr
    r = subprocess.run([sys.executable, "-m", "torch_flatten", "--help"], capture_output=True,
                       text=True, env=env)
    assert r.returncode == 0 and "--mesh" in r.stdout and "unflatten" in r.stdout
