"""The output writers and the output-folder rules: .vtu through meshio, write failures,
stale staging folders, what ``force`` may replace, the mask-only preview."""
import errno
import json
import os
import socket
import subprocess
import sys

import numpy as np
import pytest

from torch_flatten import outputs
from torch_flatten.errors import OutputDirError
from torch_flatten.outputs import (OUTPUT_FILES, OWNER_FILE, OutputWriteError,
                                   check_output_dir, remove_stale_stages, staged_output_dir,
                                   write_json, write_preview, write_vtu)
from torch_flatten.phantoms import curved_slab_mesh


def _mesh():
    verts, tets, _ = curved_slab_mesh(shape="bowl", spacing=12.0, layers=1)
    return np.asarray(verts, np.float64), np.asarray(tets, np.int64)


def _result_folder(path, marker=True):
    """A folder shaped like a previous result (tiny files with the output names)."""
    os.makedirs(path)
    for name in OUTPUT_FILES:
        with open(os.path.join(path, name), "w") as fh:
            fh.write("x")
    m = {"n_tets": 1}
    if marker:
        m[outputs.RESULT_KEY] = outputs.result_marker()
    write_json(os.path.join(path, "metrics.json"), m)
    return str(path)


def test_vtu_is_vtk_xml_that_meshio_and_vtk_read_back(tmp_path):
    """Not a regression test: the meshio writer keeps the file format and the data names
    that ParaView (VTK's XML reader) and meshio read."""
    import meshio
    import pyvista as pv

    verts, tets = _mesh()
    labels = np.arange(len(verts), dtype=np.int32) % 4
    dist = np.linspace(6.0, 7.0, len(tets))
    path = tmp_path / "m.vtu"
    write_vtu(path, verts, tets, {"labels": labels, "flat_coords": 2.0 * verts},
              {"distortion": dist, "log2_detJ": -dist})
    head = path.read_bytes()[:400].decode()
    assert '<VTKFile type="UnstructuredGrid"' in head and "vtkZLibDataCompressor" in head
    m = meshio.read(path)
    np.testing.assert_array_equal(m.points, verts)
    assert [c.type for c in m.cells] == ["tetra"]
    np.testing.assert_array_equal(m.cells[0].data, tets)
    np.testing.assert_array_equal(m.point_data["labels"], labels)
    np.testing.assert_array_equal(m.point_data["flat_coords"], 2.0 * verts)
    np.testing.assert_array_equal(m.cell_data["distortion"][0], dist)
    g = pv.read(path)
    assert g.n_points == len(verts) and g.n_cells == len(tets)
    assert set(g.celltypes) == {pv.CellType.TETRA}
    np.testing.assert_array_equal(g.cells_dict[pv.CellType.TETRA], tets)
    assert g.point_data["labels"].dtype == np.int32
    np.testing.assert_array_equal(g.point_data["labels"], labels)
    np.testing.assert_array_equal(g.cell_data["log2_detJ"], -dist)
    assert [n for n in os.listdir(tmp_path)] == ["m.vtu"]


def test_full_disk_in_a_writer_is_a_clear_error_and_leaves_nothing(tmp_path, monkeypatch):
    """A writer that fails part-way with ENOSPC: OutputWriteError naming the file as it
    would have been in the output folder and the cause; no temporary file, no staging
    folder; an existing result is kept as it was."""
    import meshio

    def full(filename, *a, **k):
        with open(filename, "wb") as fh:
            fh.write(b"<?xml half a file")
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(meshio.vtu, "write", full)
    verts, tets = _mesh()
    out = tmp_path / "out"
    with pytest.raises(OutputWriteError) as ei:
        with staged_output_dir(out) as stage:
            write_json(os.path.join(stage, "metrics.json"), {"a": 1})
            write_vtu(os.path.join(stage, "mesh_flat.vtu"), verts, tets)
    assert str(ei.value) == (f"{out / 'mesh_flat.vtu'}: could not write: No space left on "
                             "device (ENOSPC); nothing was written")
    assert ei.value.errno == errno.ENOSPC and isinstance(ei.value, OSError)
    assert os.listdir(tmp_path) == []
    prev = _result_folder(out)
    before = sorted(os.listdir(prev))
    with pytest.raises(OutputWriteError, match=r"ENOSPC\); .*out was left as it was"):
        with staged_output_dir(out, force=True) as stage:
            write_vtu(os.path.join(stage, "mesh_flat.vtu"), verts, tets)
    assert sorted(os.listdir(prev)) == before
    assert os.listdir(tmp_path) == ["out"]


def _dead_pid():
    p = subprocess.Popen([sys.executable, "-c", "pass"])
    p.wait()
    return p.pid


def _stage(parent, name, owner):
    d = parent / name
    d.mkdir()
    (d / "metrics.json").write_text("{}")
    if owner is not None:
        (d / OWNER_FILE).write_text(json.dumps(owner))
    return d


def test_only_stale_staging_folders_of_dead_owners_are_removed(tmp_path):
    host = socket.gethostname()
    me = {"host": host, "pid": os.getpid(), "start": outputs._proc_start(os.getpid())}
    dead = _stage(tmp_path, ".out.partial-dead", {"host": host, "pid": _dead_pid(),
                                                  "start": 1})
    reused = _stage(tmp_path, ".out.partial-reused", {**me, "start": me["start"] + 1})
    live = _stage(tmp_path, ".out.partial-live", me)
    other_host = _stage(tmp_path, ".out.partial-host", {"host": host + "-elsewhere",
                                                       "pid": _dead_pid()})
    unowned = _stage(tmp_path, ".out.partial-mine", None)
    other_out = _stage(tmp_path, ".other.partial-dead", {"host": host, "pid": _dead_pid()})
    removed = remove_stale_stages(tmp_path / "out")
    assert sorted(removed) == sorted([str(dead), str(reused)])
    assert not dead.exists() and not reused.exists()
    for d in (live, other_host, unowned, other_out):
        assert (d / "metrics.json").exists(), d
    # A previous result a killed run had moved aside comes back when the folder is gone.
    old = _stage(tmp_path, ".out.old-x", {"host": host, "pid": _dead_pid()})
    assert remove_stale_stages(tmp_path / "out") == [str(old)]
    assert sorted(os.listdir(tmp_path / "out")) == ["metrics.json"]


_HOLD = """
import sys, time
from torch_flatten.outputs import staged_output_dir, write_json
with staged_output_dir(sys.argv[1]) as stage:
    write_json(stage + "/metrics.json", {})
    print("ready", flush=True)
    time.sleep(120)
"""


@pytest.mark.slow
def test_a_killed_run_leaves_a_staging_folder_that_the_next_run_removes(tmp_path):
    out = tmp_path / "out"

    def hold():
        p = subprocess.Popen([sys.executable, "-c", _HOLD, str(out)], stdout=subprocess.PIPE,
                             text=True)
        assert p.stdout.readline().strip() == "ready"
        return p

    def stages():
        return sorted(n for n in os.listdir(tmp_path) if n.startswith(".out.partial-"))

    killed = hold()
    killed.kill()
    killed.wait()
    left = stages()
    assert len(left) == 1
    alive = hold()
    try:
        live = [n for n in stages() if n not in left]
        with staged_output_dir(out) as stage:
            write_json(os.path.join(stage, "metrics.json"), {"ok": True})
            assert stages() == sorted(live + [os.path.basename(stage)])
        assert stages() == live              # the killed run's folder is gone, not the live one
        assert json.load(open(out / "metrics.json")) == {"ok": True}
        assert OWNER_FILE not in os.listdir(out)
    finally:
        alive.kill()
        alive.wait()


def test_force_replaces_only_a_previous_result(tmp_path):
    # Foreign files: refused, the first few named, nothing removed.
    busy = tmp_path / "busy"
    _result_folder(busy)
    names = [f"scan{i}.nii.gz" for i in range(7)]
    for n in names:
        (busy / n).write_text("mine")
    with pytest.raises(OutputDirError) as ei:
        check_output_dir(busy, force=True)
    assert str(ei.value) == (f"{busy}: refusing to replace the output folder: it holds files "
                             "that are not torch_flatten outputs (scan0.nii.gz, scan1.nii.gz, "
                             "scan2.nii.gz, scan3.nii.gz, scan4.nii.gz and 2 more); --force "
                             "only replaces a previous result")
    assert len(os.listdir(busy)) == len(OUTPUT_FILES) + 7
    # Output names but no marker: refused.
    nomark = _result_folder(tmp_path / "nomark", marker=False)
    with pytest.raises(OutputDirError, match="does not mark it as a torch_flatten result"):
        check_output_dir(nomark, force=True)
    # A marked result: accepted with force, refused without.
    ok = _result_folder(tmp_path / "ok")
    check_output_dir(ok, force=True)
    with pytest.raises(OutputDirError, match="output folder is not empty"):
        check_output_dir(ok)
    # ... but never when it holds an input.
    with pytest.raises(OutputDirError, match=r"it holds the input mesh .*ok/mesh.npz"):
        check_output_dir(ok, force=True, inputs={"mesh": os.path.join(ok, "mesh.npz")})
    with pytest.raises(OutputDirError, match="refusing to replace"):
        with staged_output_dir(ok, force=True, inputs={"mesh": os.path.join(ok, "mesh.npz")}):
            pass
    assert sorted(os.listdir(ok)) == sorted(OUTPUT_FILES)
    assert sorted(os.listdir(tmp_path)) == ["busy", "nomark", "ok"]


def test_never_the_inputs_folder_its_parents_or_the_working_directory(tmp_path, monkeypatch):
    data = tmp_path / "data" / "sub01"
    data.mkdir(parents=True)
    seg = data / "seg.nii.gz"
    seg.write_text("seg")
    for out, what in ((data, "holds"), (tmp_path / "data", "holds"), (seg, None)):
        with pytest.raises(OutputDirError) as ei:
            check_output_dir(out, force=True, inputs={"segmentation": str(seg)})
        if what:
            assert f"it {what} the input segmentation {seg}" in str(ei.value)
        else:
            assert "exists and is not a folder" in str(ei.value)
    empty = tmp_path / "empty"
    empty.mkdir()
    monkeypatch.chdir(empty)
    with pytest.raises(OutputDirError, match=r"^\.: refusing to use the output folder: it is "
                                             "the current working directory"):
        check_output_dir(".", force=True)
    with pytest.raises(OutputDirError, match="it holds the current working directory"):
        check_output_dir(tmp_path, force=True)
    assert seg.read_text() == "seg" and empty.is_dir()


def test_an_impossible_output_location_is_found_up_front(tmp_path):
    f = tmp_path / "afile"
    f.write_text("x")
    with pytest.raises(OutputDirError) as ei:
        check_output_dir(f / "deeper" / "out")
    assert str(ei.value) == (f"{f / 'deeper' / 'out'}: cannot create the output folder: "
                             f"{f} is not a folder")
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o555)
    try:
        if os.access(ro, os.W_OK):
            pytest.skip("running as a user who can write a read-only folder (root)")
        with pytest.raises(OutputDirError, match=f"cannot create the output folder: {ro} is "
                                                 "not writable"):
            check_output_dir(ro / "out")
    finally:
        ro.chmod(0o755)


def _flat_disc():
    shape = (40, 30, 9)
    i, j = np.meshgrid(np.arange(shape[0]), np.arange(shape[1]), indexing="ij")
    r = np.hypot((i - 20) / 14.0, (j - 15) / 10.0)
    # The resampled mask: 1 inside, a partial-volume ramp at the edge, 0 outside.
    img = np.repeat(np.clip((1.0 - r) * 4.0, 0.0, 1.0)[..., None], shape[2], 2)
    img = img.astype(np.float32)
    mask = (img > 0).astype(np.uint8)
    labels = mask * 4
    aff = np.diag([2.0, 2.0, 2.0, 1.0])
    aff[:3, 3] = [-40.0, -30.0, -8.0]
    return img, mask, labels, aff


@pytest.mark.slow
def test_mask_only_preview_draws_the_placenta_visibly(tmp_path):
    """Without an image, the en-face views must show the mask: the PNG's pixels inside
    the placenta differ from those outside (they were white on white)."""
    import matplotlib.image as mpimg
    import matplotlib.pyplot as plt

    img, mask, labels, aff = _flat_disc()
    path = tmp_path / "preview.png"
    write_preview(path, img, mask, labels, aff, 6.0, mask_only=True)
    png = mpimg.imread(path)[..., :3]
    fig, axes = outputs._preview_figure(img, mask, labels, aff, 6.0, mask_only=True)
    fig.canvas.draw()
    try:
        for ax in axes[0]:
            def pixel(i, j):
                disp = ax.transData.transform((aff[1, 3] + 2.0 * j, aff[0, 3] + 2.0 * i))
                fx, fy = fig.transFigure.inverted().transform(disp)
                row = int(round((1.0 - fy) * png.shape[0]))
                col = int(round(fx * png.shape[1]))
                return png[row, col]
            inside, outside = pixel(20, 15), pixel(2, 2)
            assert np.all(outside > 0.95), outside          # white background
            assert np.all(inside < 0.8), inside             # the placenta is not white
            assert np.abs(outside - inside).min() > 0.2
    finally:
        plt.close(fig)
