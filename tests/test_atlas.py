"""Cohort atlas (torch_flatten.atlas): statistics against hand-computed values on
synthetic cohorts written here (known flat volumes and affines), the radius frame, 4D
frames, the subjects left out, the aligned dataset and the command line."""
import csv
import json
import os

import nibabel as nib
import numpy as np
import pytest
import torch

from torch_flatten.atlas import (ATLAS_FILES, AtlasGrid, build_atlas, common_grid,
                                 write_atlas)
from torch_flatten.cli import main as cli_main
from torch_flatten.data import FlattenedCohort
from torch_flatten.errors import ArgumentError, InputError, OutputDirError

pytest_plugins = ["cohort_fixtures"]      # the session cohort ``ref`` (slow test only)


def _affine(spacing, origin):
    a = np.diag([spacing, spacing, spacing, 1.0])
    a[:3, 3] = origin
    return a


def write_subject(root, sid, image, mask, affine, *, h=3.0, status="ok", reasons=()):
    """A subject folder with the files build_atlas reads (docs/outputs.md names)."""
    d = os.path.join(root, sid)
    os.makedirs(d, exist_ok=True)
    mask = np.asarray(mask, bool)
    labels = np.where(mask, 4, 0).astype(np.uint8)
    image = np.asarray(image, np.float32)
    keep = mask if image.ndim == 3 else mask[..., None]
    for name, data in (("flat_image", np.where(keep, image, 0).astype(np.float32)),
                       ("flat_mask", mask.astype(np.uint8)), ("flat_labels", labels)):
        nib.save(nib.Nifti1Image(data, affine), os.path.join(d, f"{name}.nii.gz"))
    with open(os.path.join(d, "metrics.json"), "w") as fh:
        json.dump({"torch_flatten": {"version": "0.1.0", "kind": "subject"},
                   "status": status, "qc": {"reasons": list(reasons)}, "h_mm": h}, fh)
    return d


def write_summary(root, rows):
    with open(os.path.join(root, "summary.csv"), "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=["id", "status", "error"])
        w.writeheader()
        w.writerows(rows)


def box_subject(root, sid, spacing, origin, shape, lo, hi, value, **kw):
    """Constant ``value`` inside the voxel centres within [lo, hi] mm (per axis)."""
    aff = _affine(spacing, origin)
    ijk = np.stack(np.meshgrid(*[np.arange(n) for n in shape], indexing="ij"), -1)
    xyz = ijk * spacing + np.asarray(origin, float)
    mask = np.all((xyz >= np.asarray(lo) - 1e-9) & (xyz <= np.asarray(hi) + 1e-9), -1)
    image = np.full(shape, value, np.float32) if np.ndim(value) == 0 else \
        np.broadcast_to(np.asarray(value, np.float32), tuple(shape) + (len(value),))
    return write_subject(root, sid, image, mask, aff, **kw)


def box_fraction(points, lo, hi, spacing):
    """Trilinear interpolation of a box mask of voxel centres [lo, hi] at ``points``:
    the product over axes of max(0, 1 - distance outside the box / spacing)."""
    d = np.maximum(np.maximum(np.asarray(lo) - points, points - np.asarray(hi)), 0.0)
    return np.prod(np.clip(1.0 - d / spacing, 0.0, 1.0), -1)


# Three constant boxes: two on 1 mm grids shifted against each other, one on a 2 mm grid.
BOXES = [("a", 1.0, (-5, -5, -3), (11, 11, 7), (-3, -2, -1), (3, 2, 1), 10.0),
         ("b", 1.0, (0, -4, -2), (6, 9, 5), (0, -2, -1), (4, 2, 1), 20.0),
         ("c", 2.0, (-6, -6, -4), (7, 7, 5), (-2, -2, 0), (2, 2, 0), 40.0)]


@pytest.fixture(scope="module")
def boxes(tmp_path_factory):
    root = str(tmp_path_factory.mktemp("boxes"))
    for sid, s, o, shape, lo, hi, v in BOXES:
        box_subject(root, sid, s, o, shape, lo, hi, v)
    return root


# A given grid on no subject's lattice (0.7 mm, origin off the voxel centres).
ODD_GRID = AtlasGrid("mm", (22, 19, 11), np.array([[0.7, 0, 0, -7.23], [0, 0.7, 0, -6.11],
                                                  [0, 0, 0.7, -3.37], [0, 0, 0, 1.0]]))


@pytest.mark.parametrize("grid", [None, ODD_GRID], ids=["default grid", "odd grid"])
def test_mean_std_count_by_hand_on_shifted_grids_and_spacings(boxes, grid):
    atlas = build_atlas(boxes, grid=grid)
    assert [s.id for s in atlas.subjects] == ["a", "b", "c"] and not atlas.left_out
    if grid is None:
        assert atlas.grid.spacing == (1.0, 1.0, 1.0)      # the finest subject's
    else:
        assert atlas.grid is grid
    pts = atlas.grid.points()
    vals = []
    for sid, s, o, shape, lo, hi, v in BOXES:
        cover = box_fraction(pts, lo, hi, s) >= 0.5
        vals.append(np.where(cover, v, np.nan))
    vals = np.stack(vals)                                   # (3, P)
    n = np.isfinite(vals).sum(0)
    with np.errstate(invalid="ignore"), pytest.warns(RuntimeWarning):
        mean = np.nanmean(vals, 0)
        std = np.nanstd(vals, 0, ddof=1)
    std[n < 2] = np.nan
    shape = atlas.grid.shape
    assert np.array_equal(atlas.count, n.reshape(shape))
    assert {1, 2, 3} <= set(np.unique(n))                  # every overlap is exercised
    np.testing.assert_allclose(atlas.mean, mean.reshape(shape), rtol=1e-6, equal_nan=True)
    np.testing.assert_allclose(atlas.std, std.reshape(shape), rtol=1e-5, equal_nan=True)
    np.testing.assert_allclose(atlas.stack, vals.reshape((3,) + shape), rtol=1e-6)
    again = build_atlas(boxes, grid=grid)                   # deterministic
    assert all(np.array_equal(getattr(atlas, k), getattr(again, k), equal_nan=True)
               for k in ("mean", "std", "count", "stack"))


def test_identity_when_grids_coincide(tmp_path):
    rng = np.random.default_rng(0)
    shape, aff = (9, 8, 5), _affine(2.0, (-8.0, -6.0, -4.0))
    mask = np.zeros(shape, bool)
    mask[1:8, 2:7, 1:4] = True
    imgs = [rng.normal(size=shape).astype(np.float32) for _ in range(3)]
    for i, im in enumerate(imgs):
        write_subject(str(tmp_path), f"s{i}", im, mask, aff)
    atlas = build_atlas(str(tmp_path))
    # The common grid's voxel (i, j, k) is the subjects' voxel (i, j, k) + offset.
    off = np.round((atlas.grid.affine[:3, 3] - aff[:3, 3]) / 2.0).astype(int)
    assert np.allclose(atlas.grid.affine[:3, :3], aff[:3, :3])
    X, Y, Z = atlas.grid.shape
    sub = tuple(slice(o, o + n) for o, n in zip(off, (X, Y, Z)))
    assert np.array_equal(atlas.count, np.where(mask[sub], 3, 0))
    for i, im in enumerate(imgs):
        assert np.array_equal(atlas.stack[i], np.where(mask, im, np.nan)[sub], equal_nan=True)
    ref = np.stack(imgs)[(slice(None),) + sub]
    m = mask[sub]
    np.testing.assert_allclose(atlas.mean[m], ref.mean(0)[m], rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(atlas.std[m], ref.std(0, ddof=1)[m], rtol=1e-4, atol=1e-6)
    assert np.isnan(atlas.mean[~m]).all() and np.isnan(atlas.std[~m]).all()


def test_linear_image_is_reproduced_on_a_finer_grid(tmp_path):
    # Trilinear interpolation reproduces a linear function wherever all 8 neighbours are
    # in the mask (interpolated mask fraction 1).
    shape, aff = (10, 9, 5), _affine(2.0, (-9.0, -8.0, -4.0))
    ijk = np.stack(np.meshgrid(*[np.arange(n) for n in shape], indexing="ij"), -1)
    xyz = ijk * 2.0 + aff[:3, 3]

    def f(p):
        return 1.0 + 0.1 * p[..., 0] + 0.2 * p[..., 1] - 0.3 * p[..., 2]

    mask = np.zeros(shape, bool)
    mask[1:9, 1:8, 1:4] = True
    write_subject(str(tmp_path), "lin", f(xyz), mask, aff)
    atlas = build_atlas(str(tmp_path), spacing=0.5)
    pts = atlas.grid.points()
    inner = box_fraction(pts, xyz[1, 1, 1], xyz[8, 7, 3], 2.0).reshape(atlas.grid.shape)
    full = inner == 1.0
    assert full.sum() > 100
    np.testing.assert_allclose(atlas.mean[full], f(pts).reshape(atlas.grid.shape)[full],
                               atol=1e-5)
    assert np.array_equal(atlas.count == 1, inner >= 0.5)
    assert np.isnan(atlas.std).all()                       # one subject: no spread


def test_suspect_failed_and_incomplete_subjects_are_left_out_and_listed(tmp_path):
    root = str(tmp_path)
    for sid, st in (("a", "ok"), ("b", "ok"), ("s", "suspect")):
        box_subject(root, sid, 1.0, (-3, -3, -2), (7, 7, 5), (-2, -2, -1), (2, 2, 1),
                    {"a": 1.0, "b": 3.0, "s": 100.0}[sid], status=st,
                    reasons=["h ratio 2.1 outside 0.6-1.7"] if st == "suspect" else ())
    d = box_subject(root, "m", 1.0, (-3, -3, -2), (7, 7, 5), (-2, -2, -1), (2, 2, 1), 5.0)
    os.unlink(os.path.join(d, "flat_image.nii.gz"))
    write_summary(root, [{"id": "a", "status": "ok", "error": ""},
                         {"id": "b", "status": "ok", "error": ""},
                         {"id": "f", "status": "failed", "error": "MeshError: no tets"},
                         {"id": "m", "status": "ok", "error": ""},
                         {"id": "s", "status": "suspect", "error": ""}])
    atlas = build_atlas(root)
    assert [s.id for s in atlas.subjects] == ["a", "b"]
    why = {r.id: r.reason for r in atlas.left_out}
    assert sorted(why) == ["f", "m", "s"]
    assert why["f"].startswith("failed") and "no tets" in why["f"]
    assert "missing files: flat_image.nii.gz" in why["m"]
    assert why["s"].startswith("suspect") and "h ratio 2.1" in why["s"]
    assert np.nanmax(atlas.mean) == pytest.approx(2.0)     # (1 + 3) / 2, the suspect out
    both = build_atlas(root, include_suspect=True)
    assert [s.id for s in both.subjects] == ["a", "b", "s"]
    assert np.nanmax(both.mean) == pytest.approx(104.0 / 3)


def _ellipse_slab(root, sid, scale, h):
    """An elliptic slab (semi-axes 10 x 6 mm at scale 1, |z| <= h) on a grid of spacing
    ``scale`` mm, the image a function of (x / a, y / b, z / h): the same voxels at every
    scale."""
    n = (25, 17, 9)
    aff = _affine(scale, (-12.0 * scale, -8.0 * scale, -4.0 * scale))
    ijk = np.stack(np.meshgrid(*[np.arange(k) for k in n], indexing="ij"), -1).astype(float)
    u, v, w = (ijk[..., 0] - 12) / 10.0, (ijk[..., 1] - 8) / 6.0, (ijk[..., 2] - 4) / 3.0
    mask = (u ** 2 + v ** 2 <= 1.0) & (np.abs(w) <= 1.0)
    image = 2.0 + u + 0.5 * v * w + np.cos(3 * u) * v
    write_subject(root, sid, image, mask, aff, h=h * scale)
    return mask


def test_radius_frame_puts_scaled_copies_on_each_other(tmp_path):
    root = str(tmp_path)
    _ellipse_slab(root, "big", 2.0, 3.0)
    _ellipse_slab(root, "small", 1.0, 3.0)
    atlas = build_atlas(root, frame="radius")
    r = {s.id: s.frame.radius_mm for s in atlas.subjects}
    assert r["big"] == pytest.approx(2 * r["small"], rel=1e-9)
    # sqrt(2) x RMS distance is the ellipse's sqrt((a^2 + b^2) / 2), up to the voxels.
    assert r["small"] == pytest.approx(np.sqrt((10 ** 2 + 6 ** 2) / 2), rel=0.05)
    covered = atlas.count > 0
    assert covered.sum() > 200 and np.all(atlas.count[covered] == 2)
    np.testing.assert_allclose(atlas.stack[0], atlas.stack[1], atol=1e-5)
    assert np.nanmax(atlas.std) < 1e-5
    # The planes coincide: the covered slices run from z = -1 to +1 (in units of h).
    z = atlas.grid.points()[:, 2].reshape(atlas.grid.shape)
    assert z[covered].min() == pytest.approx(-1, abs=0.2) and \
        z[covered].max() == pytest.approx(1, abs=0.2)
    # In template mm the same two placentas do not line up.
    mm = build_atlas(root, frame="mm", spacing=2.0)
    assert (mm.count == 1).sum() > (mm.count == 2).sum()


def test_4d_statistics_per_frame_and_frame_count_mismatch_left_out(tmp_path):
    root = str(tmp_path)
    box = dict(spacing=1.0, origin=(-3, -3, -2), shape=(7, 7, 5), lo=(-2, -2, -1),
               hi=(2, 2, 1))
    box_subject(root, "p", value=[1.0, 2.0, 3.0], **box)
    box_subject(root, "q", value=[3.0, 6.0, 9.0], **box)
    box_subject(root, "r", value=[5.0, 5.0], **box)
    atlas = build_atlas(root)
    assert atlas.frames == 3 and [s.id for s in atlas.subjects] == ["p", "q"]
    assert "inconsistent number of frames: 2" in atlas.left_out[0].reason
    m = atlas.count == 2
    assert atlas.mean.shape == atlas.grid.shape + (3,)
    assert atlas.stack.shape == (2,) + atlas.grid.shape + (3,)
    np.testing.assert_allclose(atlas.mean[m], np.broadcast_to([2.0, 4.0, 6.0], (m.sum(), 3)),
                               rtol=1e-6)
    # Two values a, b: sample std |a - b| / sqrt(2).
    np.testing.assert_allclose(atlas.std[m], np.broadcast_to(np.array([2.0, 4.0, 6.0])
                                                             / np.sqrt(2), (m.sum(), 3)),
                               rtol=1e-5)


def test_dataset_on_the_grid_equals_the_atlas_stack(boxes):
    atlas = build_atlas(boxes)
    ds = FlattenedCohort(boxes, grid=atlas.grid)
    assert ds.ids == [s.id for s in atlas.subjects]
    loader = torch.utils.data.DataLoader(ds, batch_size=3)
    batch = next(iter(loader))                  # same shape: the default collate stacks
    assert batch["image"].shape == (3, 1) + atlas.grid.shape
    for i in range(len(ds)):
        s = ds[i]
        ref = atlas.stack[i]
        mask = s["mask"][0].numpy()
        assert np.array_equal(mask, np.isfinite(ref))
        assert np.array_equal(s["image"][0].numpy()[mask], ref[mask])
        assert (s["image"][0].numpy()[~mask] == 0).all()
        assert set(np.unique(s["labels"][0].numpy()[mask])) == {4}
        assert np.allclose(s["affine"].numpy(), atlas.grid.affine)
    with pytest.raises(ArgumentError, match="grid"):
        FlattenedCohort(boxes, grid=atlas.grid, shape=(8, 8, 8))
    assert common_grid(boxes).same(atlas.grid)


def test_write_atlas_and_the_grid_round_trip(boxes, tmp_path):
    atlas = build_atlas(boxes)
    out = str(tmp_path / "at")
    paths = write_atlas(atlas, out, picture=False)      # atlas.png: the CLI test
    assert sorted(os.listdir(out)) == sorted(set(ATLAS_FILES) - {"atlas.png"})
    assert AtlasGrid.load(out).same(atlas.grid)
    img = nib.load(paths["count.nii.gz"])
    assert np.array_equal(np.asarray(img.dataobj), atlas.count)
    assert np.allclose(img.affine, atlas.grid.affine)
    np.testing.assert_array_equal(np.load(paths["stack.npy"]), atlas.stack)
    with pytest.raises(OutputDirError, match="not empty"):
        write_atlas(atlas, out, picture=False)
    write_atlas(atlas, out, force=True, picture=False)         # a previous atlas may be replaced


# ---- command line ---------------------------------------------------------------------
def _run(capsys, *argv):
    rc = cli_main(["atlas", *map(str, argv)])
    cap = capsys.readouterr()
    return rc, cap.out, cap.err


def test_cli_writes_the_atlas_and_reports_left_out(boxes, tmp_path, capsys):
    out = tmp_path / "atlas"
    rc, so, se = _run(capsys, boxes, "--out", out, "--frame", "radius", "--no-picture")
    assert rc == 0, se
    assert sorted(os.listdir(out)) == sorted(set(ATLAS_FILES) - {"atlas.png"})
    assert se.count("resampled") == 3                      # progress per subject
    meta = json.loads((out / "atlas.json").read_text())
    assert meta["torch_flatten"]["kind"] == "atlas" and meta["grid"]["frame"] == "radius"
    assert meta["n_used"] == 3 and meta["std_ddof"] == 1
    stack = np.load(out / "stack.npy")
    assert stack.shape == (3,) + tuple(meta["grid"]["shape"])
    with open(out / "subjects.csv") as fh:
        rows = list(csv.DictReader(fh))
    assert [r["id"] for r in rows] == ["a", "b", "c"] and all(r["used"] == "1" for r in rows)
    cnt = np.asarray(nib.load(out / "count.nii.gz").dataobj)
    assert np.array_equal(cnt, (np.isfinite(stack)).sum(0))
    # Again: refused without --force, replaced with it.
    rc, _, se = _run(capsys, boxes, "--out", out)
    assert rc == 2 and str(out) in se and "not empty" in se
    rc, _, se = _run(capsys, boxes, "--out", out, "--force", "--no-picture")
    assert rc == 0, se
    assert "atlas.png" not in os.listdir(out)
    assert json.loads((out / "atlas.json").read_text())["grid"]["frame"] == "mm"


def test_cli_refusals(boxes, tmp_path, capsys):
    # Not a cohort: missing, an empty folder, a single subject's folder.
    for bad, words in ((tmp_path / "nope", "no such cohort folder"),
                       (tmp_path, "not a cohort output folder"),
                       (os.path.join(boxes, "a"), "single-subject result")):
        rc, _, se = _run(capsys, bad, "--out", tmp_path / "o1")
        assert rc == 2 and str(bad) in se and words in se, se
        assert not (tmp_path / "o1").exists()
    # A cohort without a usable subject.
    empty = tmp_path / "empty"
    empty.mkdir()
    write_summary(str(empty), [{"id": "x", "status": "failed", "error": "boom"}])
    rc, _, se = _run(capsys, empty, "--out", tmp_path / "o2")
    assert rc == 2 and "no usable subject" in se and "x: failed: boom" in se
    # A folder the tool did not write is never replaced, --force or not.
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("mine")
    rc, _, se = _run(capsys, boxes, "--out", foreign, "--force")
    assert rc == 2 and "not torch_flatten outputs (notes.txt)" in se and "previous atlas" in se
    assert os.listdir(foreign) == ["notes.txt"]
    fake = tmp_path / "fake"
    fake.mkdir()
    (fake / "atlas.json").write_text("{}")
    rc, _, se = _run(capsys, boxes, "--out", fake, "--force")
    assert rc == 2 and "does not mark it" in se
    # Nor the cohort itself.
    rc, _, se = _run(capsys, boxes, "--out", boxes, "--force")
    assert rc == 2 and "cohort" in se
    with pytest.raises(SystemExit) as e:
        cli_main(["atlas", boxes, "--out", str(tmp_path / "o3"), "--spacing", "0"])
    assert e.value.code == 2


def test_bad_arguments():
    with pytest.raises(ArgumentError, match="frame"):
        build_atlas(".", frame="cm")
    with pytest.raises(ArgumentError, match="spacing"):
        build_atlas(".", spacing=-1)
    with pytest.raises(InputError, match="no such cohort"):
        build_atlas("/nonexistent/cohort")


@pytest.mark.slow
def test_atlas_of_a_flattened_phantom_cohort(ref, tmp_path, capsys):
    atlas = build_atlas(ref["out"], frame="radius")
    ids = FlattenedCohort(ref["out"]).ids
    assert [s.id for s in atlas.subjects] == ids and ids
    for s in atlas.subjects:          # the fetal / maternal planes land on z = +-1
        assert s.frame.h_mm > 0 and s.frame.radius_mm > 0
    ds = FlattenedCohort(ref["out"], grid=atlas.grid)
    for i in range(len(ds)):
        smp = ds[i]
        m = smp["mask"][0].numpy()
        assert np.array_equal(m, np.isfinite(atlas.stack[i]))
        assert np.array_equal(smp["image"][0].numpy()[m], atlas.stack[i][m])
        # The labels keep their sides: fetal voxels above maternal ones.
        z = atlas.grid.points()[:, 2].reshape(atlas.grid.shape)
        lab = smp["labels"][0].numpy()
        assert z[lab == 1].mean() > 0.5 > -0.5 > z[lab == 2].mean()
    assert np.array_equal(atlas.count, np.isfinite(atlas.stack).sum(0))
    # coords (input grid, template mm) come in frame coordinates: z in units of h.
    c = FlattenedCohort(ref["out"], grid=atlas.grid, coords=True, image=False)[0]["coords"]
    zc = c[2].numpy()[np.isfinite(c[2].numpy())]
    assert zc.size and np.percentile(np.abs(zc), 99) < 1.3
    # The command line on it, with the picture (a PNG of the three maps).
    out = tmp_path / "atlas"
    rc, so, se = _run(capsys, ref["out"], "--out", out, "--frame", "radius")
    assert rc == 0, se
    assert sorted(os.listdir(out)) == sorted(ATLAS_FILES)
    assert (out / "atlas.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    np.testing.assert_array_equal(np.load(out / "stack.npy"), atlas.stack)
