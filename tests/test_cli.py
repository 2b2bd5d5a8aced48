"""The torch-flatten command line: success path, unflatten, every bad input, the output
folder rules and write failures."""
import errno
import json
import os
import resource
import shutil
import signal
import subprocess
import sys

import numpy as np
import pytest
import torch

from conftest import make_phantom, save_nifti
import torch_flatten
from torch_flatten.cli import main

AFF = np.diag([2.0, 2.0, 3.0, 1.0])
# Exit statuses of a run that wrote its result: plausible (0), or flagged suspect (3), as
# the few-iteration solves of these I/O tests are (not converged).
WRITTEN = (0, 3)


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


@pytest.mark.slow
def test_cli_success_progress_and_summary(small_run, capsys):
    out = small_run["tmp"] / "out"
    rc = main([small_run["seg"], "--image", small_run["img"], "--out", str(out), "--tets", "1500",
               "--max-iter", "20", "--no-preview"])
    cap = capsys.readouterr()
    assert rc == 0, cap.err
    for stage in ("load", "mask", "surface", "tets", "labels", "solve", "resample", "write"):
        assert f"torch-flatten: {stage}" in cap.err
    # Each long stage says when it starts, before its end line (meshing is not silent).
    err = cap.err.splitlines()
    for stage in ("load", "mask", "surface", "tets", "solve", "resample", "write"):
        start = [i for i, ln in enumerate(err) if ln.startswith(f"torch-flatten: {stage} ...")]
        end = [i for i, ln in enumerate(err) if ln.startswith(f"torch-flatten: {stage} ")
               and " s  " in ln]
        assert len(start) == 1 and len(end) == 1 and start[0] < end[0], (stage, cap.err)
    assert "wrote" in cap.out and "template distance" in cap.out and "seconds" in cap.out
    assert len(cap.out.splitlines()) <= 24
    assert os.path.isfile(out / "metrics.json") and not os.path.exists(out / "preview.png")
    # Rerun on the saved mesh with --force, on a segmentation with a stray extra piece:
    # warned about (even with --quiet), the largest kept; no progress lines.
    seg2 = small_run["ph"]["seg"].copy()
    seg2[1:3, 1:3, 1:3] = 1
    seg2_path = save_nifti(small_run["tmp"] / "seg2.nii.gz", seg2, small_run["ph"]["affine"])
    # Not over the folder that holds the mesh given as input.
    rc = main([seg2_path, "--out", str(out), "--mesh", str(out / "mesh.npz"),
               "--max-iter", "5", "--force", "--quiet"])
    assert rc == 2
    assert (f"torch-flatten: error: {out}: refusing to replace the output folder: it holds "
            f"the input mesh {out / 'mesh.npz'}") in capsys.readouterr().err
    mesh = str(shutil.copy(out / "mesh.npz", small_run["tmp"] / "mesh.npz"))
    rc = main([seg2_path, "--out", str(out), "--mesh", mesh,
               "--max-iter", "5", "--force", "--quiet"])
    cap = capsys.readouterr()
    assert rc in WRITTEN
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
    rc = main([small_run["seg"], "--out", str(out2), "--mesh", mesh,
               "--max-iter", "5", "--swap-sides", "--quiet", "--no-preview"])
    cap = capsys.readouterr()
    assert rc in WRITTEN, cap.err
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
    border = _blob(box=((0, 30), (6, 24), (0, 16)))      # most of its surface cut off
    cases.append(("border", [save_nifti(tmp / "border.nii.gz", border, AFF)], "border.nii.gz",
                  "cut off by the field of view"))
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
        assert rc == 2
        assert err == ("torch-flatten: error: --device: 'cuda' requested but CUDA is not "
                       "available here; use 'cpu'\n")
    rc = main([good, "--out", str(tmp_path / "o"), "--device", "gpu"])
    err = capsys.readouterr().err
    assert rc == 2 and err.startswith("torch-flatten: error: --device: 'gpu' is not a device")
    assert not (tmp_path / "o").exists()


def test_python_m_entry_point(tmp_path):
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(
        [os.path.dirname(os.path.dirname(os.path.abspath(__file__)))]
        + os.environ.get("PYTHONPATH", "").split(os.pathsep)))
    r = subprocess.run([sys.executable, "-m", "torch_flatten", str(tmp_path / "none.nii.gz"),
                        "--out", str(tmp_path / "o")], capture_output=True, text=True, env=env)
    assert r.returncode == 2
    assert r.stderr.strip().splitlines()[-1].startswith("torch-flatten: error: ")
    assert "none.nii.gz: segmentation file does not exist" in r.stderr
    r = subprocess.run([sys.executable, "-m", "torch_flatten", "--help"], capture_output=True,
                       text=True, env=env)
    assert r.returncode == 0 and "--mesh" in r.stdout and "unflatten" in r.stdout


def test_help_and_version(capsys):
    with pytest.raises(SystemExit) as ei:
        main(["--version"])
    assert ei.value.code == 0
    assert capsys.readouterr().out == f"torch-flatten {torch_flatten.__version__}\n"
    with pytest.raises(SystemExit) as ei:
        main(["-h"])
    assert ei.value.code == 0
    text = " ".join(capsys.readouterr().out.split())
    assert "DESIGN.md" not in text and "docs/outputs.md" in text
    assert "fTetWild" not in text and "--tets N target number of tets (default 6500)" in text
    assert "solved for jointly" in text and "only starts that fit" in text
    import torch_flatten.cli as cli
    import torch_flatten.pipeline as pipeline
    for mod in (cli, pipeline):
        assert "DESIGN.md" not in open(mod.__file__).read(), mod.__name__


@pytest.mark.parametrize("option, value, problem", [
    ("--lam", "0", "must be a finite number > 0 (got 0)"),
    ("--lam", "nan", "must be a finite number > 0 (got nan)"),
    ("--lam", "-1", "must be a finite number > 0 (got -1)"),
    ("--max-iter", "0", "must be an integer >= 1 (got 0)"),
    ("--tets", "99", "must be an integer >= 100 (got 99)"),
    ("--tets", "many", "not an integer: 'many'"),
    ("--voxel-size", "inf", "must be a finite number > 0 (got inf)"),
    ("--voxel-size", "0", "must be a finite number > 0 (got 0)"),
    ("--h", "-2", "must be a finite number > 0 (got -2)"),
    ("--h", "nan", "must be a finite number > 0 (got nan)"),
    ("--threshold", "nan", "must be a finite number > 0 (got nan)"),
])
def test_bad_option_values_exit_2_at_parse_time(tmp_path, capsys, option, value, problem):
    good = save_nifti(tmp_path / "good.nii.gz", _blob(), AFF)
    out = tmp_path / "o"
    with pytest.raises(SystemExit) as ei:
        main([good, "--out", str(out), option, value])
    assert ei.value.code == 2
    err = capsys.readouterr().err
    assert err.splitlines()[-1] == f"torch-flatten: error: argument {option}: {problem}"
    assert not out.exists()


def test_threshold_is_passed_on(tmp_path, monkeypatch, capsys):
    import torch_flatten.pipeline as pipeline
    seen = {}

    def fake(*args, **kw):
        seen.update(kw)
        raise torch_flatten.InputError(args[0], "stopped here")
    monkeypatch.setattr(pipeline, "flatten_subject", fake)
    rc = main(["prob.nii.gz", "--out", str(tmp_path / "o"), "--threshold", "0.4"])
    assert rc == 2 and seen["threshold"] == 0.4
    assert "prob.nii.gz: stopped here" in capsys.readouterr().err


@pytest.fixture(scope="module")
def phantom_subject(tmp_path_factory):
    """A phantom segmentation (+ image) and a small structured mesh of it (no meshing)."""
    from torch_flatten import mesh_io
    from torch_flatten.phantoms import make_phantom as phantom, phantom_mesh, write_phantom

    tmp = tmp_path_factory.mktemp("cli_phantom")
    ph = phantom("bowl", seed=0, scale=0.55)
    p = write_phantom(ph, tmp / "in", "s")
    verts, tets, _ = phantom_mesh(ph, spacing=14.0, layers=1)
    mesh = str(tmp / "mesh.npz")
    mesh_io.save_mesh(mesh, verts, tets)
    # A finer one whose .vtu files are larger than every NIfTI output.
    verts, tets, _ = phantom_mesh(ph, spacing=8.0, layers=2)
    fine = str(tmp / "mesh_fine.npz")
    mesh_io.save_mesh(fine, verts, tets)
    return {"tmp": tmp, "seg": p["seg"], "image": p["image"], "mesh": mesh,
            "mesh_fine": fine, "in": str(tmp / "in")}


def _listing(folder):
    return {name: os.path.getsize(os.path.join(folder, name)) for name in os.listdir(folder)}


def test_force_never_removes_the_inputs_or_the_working_directory(phantom_subject, capsys,
                                                                  monkeypatch):
    """--force over the inputs' folder, over its parent, or --out . from it: exit 2
    before any work, every file kept."""
    s = phantom_subject
    (s["tmp"] / "in" / "notes.txt").write_text("my notes")
    before = _listing(s["in"])
    base = [s["seg"], "--image", s["image"], "--mesh", s["mesh"], "--force"]
    for out in (s["in"], str(s["tmp"])):
        rc = main(base + ["--out", out])
        err = capsys.readouterr().err
        assert rc == 2, err
        assert err == (f"torch-flatten: error: {out}: refusing to replace the output folder: "
                       f"it holds the input segmentation {s['seg']}\n")
    monkeypatch.chdir(s["in"])
    rc = main(["s_seg.nii.gz", "--mesh", s["mesh"], "--force", "--out", "."])
    err = capsys.readouterr().err
    assert rc == 2
    assert err == (f"torch-flatten: error: .: refusing to use the output folder: it is the "
                   f"current working directory {os.path.realpath(s['in'])}; choose another "
                   "folder\n")
    assert os.getcwd() == os.path.realpath(s["in"]) and _listing(s["in"]) == before
    # An output folder with foreign files (not an input's): refused, they are named.
    other = s["tmp"] / "other"
    other.mkdir()
    for name in ("b.txt", "a.nii.gz", "metrics.json"):
        (other / name).write_text("x")
    rc = main([s["seg"], "--mesh", s["mesh"], "--force", "--out", str(other)])
    assert rc == 2
    assert capsys.readouterr().err == (
        f"torch-flatten: error: {other}: refusing to replace the output folder: it holds "
        "files that are not torch_flatten outputs (a.nii.gz, b.txt); --force only replaces "
        "a previous result\n")
    assert sorted(os.listdir(other)) == ["a.nii.gz", "b.txt", "metrics.json"]
    (s["tmp"] / "in" / "notes.txt").unlink()


def test_an_unusable_out_fails_before_any_work(phantom_subject, capsys):
    s = phantom_subject
    out = os.path.join(s["seg"], "result")            # its parent is a file
    rc = main([s["seg"], "--mesh", s["mesh"], "--out", out])
    err = capsys.readouterr().err
    assert rc == 2
    assert err == (f"torch-flatten: error: {out}: cannot create the output folder: "
                   f"{s['seg']} is not a folder\n")      # and no stage started
    ro = s["tmp"] / "ro"
    ro.mkdir()
    ro.chmod(0o555)
    try:
        if os.access(ro, os.W_OK):
            pytest.skip("running as a user who can write a read-only folder (root)")
        rc = main([s["seg"], "--mesh", s["mesh"], "--out", str(ro / "out")])
        err = capsys.readouterr().err
        assert rc == 2
        assert err == (f"torch-flatten: error: {ro / 'out'}: cannot create the output "
                       f"folder: {ro} is not writable\n")
    finally:
        ro.chmod(0o755)


@pytest.mark.slow
def test_disk_full_while_writing_is_exit_1_with_the_file_and_cause(phantom_subject, capsys,
                                                                   monkeypatch, tmp_path):
    """A writer that fails with ENOSPC: exit 1, the file and the cause named, no staging
    folder left, a previous result kept as it was."""
    import meshio

    def full(*a, **k):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
    s = phantom_subject
    out = tmp_path / "out"
    argv = [s["seg"], "--mesh", s["mesh"], "--out", str(out), "--max-iter", "3",
            "--no-preview", "--quiet"]
    assert main(argv) in WRITTEN
    capsys.readouterr()
    before = _listing(out)
    monkeypatch.setattr(meshio.vtu, "write", full)
    rc = main(argv + ["--force"])
    err = capsys.readouterr().err
    assert rc == 1, err
    # The error is the last line (a suspect warning about this few-iteration solve may
    # come before it).
    assert err.splitlines()[-1] == (f"torch-flatten: error: {out / 'mesh_original.vtu'}: "
                                    f"could not write: No space left on device (ENOSPC); "
                                    f"{out} was left as it was")
    assert _listing(out) == before and os.listdir(tmp_path) == ["out"]
    m = json.load(open(out / "metrics.json"))
    assert m["torch_flatten"] == {"version": torch_flatten.__version__, "kind": "subject"}


def _limit_file_size(limit):
    def apply():
        # Writes past the limit then fail with EFBIG instead of killing the process.
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))
    return apply


@pytest.mark.slow
def test_file_size_limit_in_a_real_process(phantom_subject, tmp_path):
    """A real write failure (RLIMIT_FSIZE, like a full disk): the .vtu writer raises
    EFBIG instead of aborting the process; exit 1, nothing left behind."""
    s = phantom_subject
    ref = tmp_path / "ref"
    cmd = [sys.executable, "-m", "torch_flatten", s["seg"], "--image", s["image"],
           "--mesh", s["mesh_fine"], "--max-iter", "3", "--no-preview", "--quiet"]
    r = subprocess.run(cmd + ["--out", str(ref)], capture_output=True, text=True)
    assert r.returncode in WRITTEN, r.stderr
    size = _listing(ref)
    nifti = max(v for k, v in size.items() if k.endswith(".nii.gz"))
    vtu = min(size["mesh_original.vtu"], size["mesh_flat.vtu"])
    if vtu <= nifti + 1:
        pytest.skip(f"the .vtu files ({vtu} B) are not larger than the NIfTIs ({nifti} B)")
    # The NIfTIs (written first) fit, the first .vtu does not.
    out = tmp_path / "out"
    r = subprocess.run(cmd + ["--out", str(out)], capture_output=True, text=True,
                       preexec_fn=_limit_file_size((nifti + vtu) // 2))
    assert r.returncode == 1, (r.returncode, r.stderr)
    assert r.stderr.splitlines()[-1] == (f"torch-flatten: error: {out / 'mesh_original.vtu'}: "
                                         "could not write: File too large (EFBIG); nothing "
                                         "was written")
    assert sorted(os.listdir(tmp_path)) == ["ref"]
