"""The mask mesher (torch_flatten.meshing) against phantom ground truth."""
from __future__ import annotations

import hashlib
import os
import subprocess
import sys
import textwrap
import threading

import numpy as np
import pytest

from torch_flatten.errors import InputError
from torch_flatten.mesh import TetMesh
from torch_flatten.meshing import boundary_manifold_defects, mesh_mask, tet_quality
from torch_flatten.phantoms import make_phantom

# A proper rotation composed with a mirror: an oblique affine with det < 0.
_ROT = np.array([[0.36, 0.48, -0.8], [-0.8, 0.6, 0.0], [0.48, 0.64, 0.6]])
_MIRROR_OBLIQUE = np.eye(4)
_MIRROR_OBLIQUE[:3, :3] = _ROT @ np.diag([1.0, -1.0, 1.0])
_MIRROR_OBLIQUE[:3, 3] = [5.0, -12.0, 30.0]


def _case(shape, vox, seed=1, scale=0.6, oblique=False):
    """(phantom, mask, affine, world->phantom-world map) of a small phantom."""
    ph = make_phantom(shape, seed, scale=scale, voxel_size=vox)
    r = ph.rasterize()
    affine = r["affine"]
    back = lambda x: x
    if oblique:
        affine = _MIRROR_OBLIQUE @ affine
        inv = np.linalg.inv(_MIRROR_OBLIQUE)
        back = lambda x: x @ inv[:3, :3].T + inv[:3, 3]
    return ph, r["mask"].astype(bool), affine, back


def _true_volume(ph, n=801):
    """Volume of a phantom whose bend is isometric on the mid-surface (flat, wrap, fold):
    the integral of the thickness 2 t(u, v) over the flat disc."""
    a, b = ph.semi_axes
    u, v = np.meshgrid(np.linspace(-a, a, n), np.linspace(-b, b, n), indexing="ij")
    inside = (u / a) ** 2 + (v / b) ** 2 <= 1.0
    cell = (2 * a / (n - 1)) * (2 * b / (n - 1))
    return float((2.0 * ph.half_thickness(u, v) * inside).sum() * cell)


CASES = [("bowl", 3.0, False), ("fold", 3.0, False), ("wrap", (1.5, 1.5, 4.0), False),
         ("saddle", (2.0, 2.0, 4.0), True)]


@pytest.mark.slow          # one lattice mesh per case: 5-10 s each on a shared core
@pytest.mark.parametrize("shape,vox,oblique", CASES)
def test_lattice_mesh_is_valid_and_follows_the_surface(shape, vox, oblique):
    ph, mask, affine, back = _case(shape, vox, oblique=oblique)
    verts, tets, info = mesh_mask(mask, affine, target_tets=3000)
    mesh = TetMesh(verts, tets)                     # raises if disconnected or degenerate
    assert mesh.n_flipped_input == 0 and mesh.n_unused == 0
    bad_edges, bad_verts = boundary_manifold_defects(tets)
    assert len(bad_edges) == 0 and len(bad_verts) == 0
    # Closed boundary: every boundary edge in exactly two boundary faces.
    bf = mesh.boundary_faces
    e = np.sort(bf[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
    _, counts = np.unique(e, axis=0, return_counts=True)
    assert (counts == 2).all()
    assert 0.7 <= info["n_tets"] / 3000 <= 1.4
    dmin, _, rr = tet_quality(verts, tets)
    assert info["min_dihedral_deg"] == pytest.approx(dmin.min())
    assert dmin.min() >= 8.0 and rr.min() > 0.05
    # Boundary vertices against the true surface (flat-space distance, mm).
    flat, _ = ph.to_flat(back(verts[mesh.boundary_vertices]))
    dist = np.abs(ph.flat_excess(flat))
    vmax = float(np.max(vox))
    assert np.sqrt(np.mean(dist ** 2)) <= 0.3 * vmax
    assert np.percentile(dist, 95) <= 0.6 * vmax
    assert len(info["cut_vertices"]) == 0 and info["cut_area_mm2"] == 0.0


@pytest.mark.slow
@pytest.mark.parametrize("shape,vox", [("wrap", 3.0), ("flat", (1.5, 1.5, 4.0))])
def test_lattice_mesh_volume_matches_the_phantom(shape, vox):
    # At the default tet count; coarser meshes cut off the thin rim by their chords.
    ph, mask, affine, _ = _case(shape, vox, seed=2, scale=0.8)
    verts, tets, _ = mesh_mask(mask, affine)
    vol = TetMesh(verts, tets).volumes().sum()
    assert vol == pytest.approx(_true_volume(ph), rel=0.05)


_HASH_SCRIPT = textwrap.dedent("""
    import hashlib, numpy as np
    from torch_flatten.phantoms import make_phantom
    from torch_flatten.meshing import mesh_mask
    r = make_phantom("bowl", 3, scale=0.5, voxel_size=(2.0, 2.0, 4.0)).rasterize()
    v, t, _ = mesh_mask(r["mask"].astype(bool), r["affine"], target_tets=2000)
    print(hashlib.sha256(v.tobytes() + t.tobytes()).hexdigest())
""")


@pytest.mark.slow
def test_lattice_mesh_is_bit_identical_across_processes():
    digests = []
    for threads in ("1", "2"):
        env = dict(os.environ, OMP_NUM_THREADS=threads, OPENBLAS_NUM_THREADS=threads,
                   MKL_NUM_THREADS=threads)
        out = subprocess.run([sys.executable, "-c", _HASH_SCRIPT], env=env, check=True,
                             capture_output=True, text=True)
        digests.append(out.stdout.strip().splitlines()[-1])
    r = make_phantom("bowl", 3, scale=0.5, voxel_size=(2.0, 2.0, 4.0)).rasterize()
    v, t, _ = mesh_mask(r["mask"].astype(bool), r["affine"], target_tets=2000)
    here = hashlib.sha256(v.tobytes() + t.tobytes()).hexdigest()
    assert digests[0] == digests[1] == here


@pytest.mark.slow
def test_field_of_view_cut_closes_along_the_box_face():
    # An unrotated flat disc (u, v, w) = world; cut off at x = x0 by cropping the grid.
    ph = make_phantom("flat", 4, scale=0.6, voxel_size=(2.0, 2.0, 2.0), rotate=False)
    r = ph.rasterize()
    mask, affine = r["mask"].astype(bool), r["affine"].copy()
    c = int(np.argmax(mask.sum(axis=(1, 2)))) + 5          # a bit past the widest slice
    mask = mask[c:]
    affine[:3, 3] += affine[:3, 0] * c
    verts, tets, info = mesh_mask(mask, affine, target_tets=3000)
    mesh = TetMesh(verts, tets)
    assert mesh.n_flipped_input == 0
    assert all(len(x) == 0 for x in boundary_manifold_defects(tets))
    cut = info["cut_vertices"]
    assert len(cut) > 20 and np.isin(cut, mesh.boundary_vertices).all()
    # The cut is the plane half a voxel before the first voxel centre: cut vertices lie
    # near it (the smoothing rounds the face's rim), none far beyond it.
    x_face = affine[0, 3] - 0.5 * affine[0, 0]
    off = (verts[cut, 0] - x_face) / affine[0, 0]
    assert np.abs(off).max() <= 0.6 + 1e-9 and np.median(np.abs(off)) <= 0.2
    assert (verts[:, 0] >= x_face - 0.25 * affine[0, 0]).all()
    # True cross-section of the disc at u = x_face: the integral of 2 t over the chord.
    a, b = ph.semi_axes
    half = b * np.sqrt(1.0 - (x_face / a) ** 2)
    vv = np.linspace(-half, half, 2001)
    area = float(np.trapezoid(2.0 * ph.half_thickness(np.full_like(vv, x_face), vv), vv))
    # The face's rim is rounded over about a voxel, which on a section this thin
    # (6-14 mm high) leaves out a band of the area: expect 75-100 % of the truth.
    assert 0.75 * area <= info["cut_area_mm2"] <= 1.02 * area


def test_mesh_mask_refuses_bad_input():
    with pytest.raises(InputError, match="empty mask"):
        mesh_mask(np.zeros((8, 8, 8), bool), np.eye(4), path="seg.nii.gz")
    with pytest.raises(InputError, match="affine"):
        mesh_mask(np.ones((8, 8, 8), bool), np.zeros((4, 4)), path="seg.nii.gz")
    with pytest.raises(InputError, match="3D"):
        mesh_mask(np.ones((8, 8), bool), np.eye(4), path="seg.nii.gz")


@pytest.mark.slow
def test_ftetwild_runs_without_changing_the_working_directory(tmp_path, monkeypatch):
    pytest.importorskip("pytetwild")
    monkeypatch.chdir(tmp_path)
    ph, mask, affine, _ = _case("bowl", 3.0, seed=5, scale=0.5)
    seen, stop = set(), threading.Event()

    def poll():
        while not stop.is_set():
            seen.add(os.getcwd())

    watcher = threading.Thread(target=poll)
    watcher.start()
    try:
        verts, tets, info = mesh_mask(mask, affine, target_tets=1500, method="ftetwild")
    finally:
        stop.set()
        watcher.join()
    assert seen == {str(tmp_path)}
    assert os.listdir(tmp_path) == []
    mesh = TetMesh(verts, tets)
    assert mesh.n_flipped_input == 0 and info["method"] == "ftetwild"
    assert 0.4 <= info["n_tets"] / 1500 <= 2.5
