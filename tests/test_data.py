"""FlattenedCohort (Dataset over a cohort output) and FlattenTransform (on the fly, cached).

Reuses the session cohort ``ref`` of tests/cohort_fixtures.py and its mesh cache.
"""
import os
import shutil

import nibabel as nib
import numpy as np
import pytest
import torch

from torch_flatten import cohort_summary as summary
from torch_flatten import subjects
from torch_flatten.data import FlattenedCohort, FlattenTransform, crop_or_pad

pytest_plugins = ["cohort_fixtures"]      # the session cohort ``ref``


def test_dataset_shapes_and_values(ref):
    ds = FlattenedCohort(ref["out"], coords=True)
    assert len(ds) == len(ref["ids"]) and ds.ids == ref["ids"]
    s = ds[0]
    assert s["id"] == ref["ids"][0]
    d = os.path.join(ref["out"], s["id"])
    fi = nib.load(os.path.join(d, "flat_image.nii.gz"))
    X, Y, Z = fi.shape[:3]
    assert s["image"].dtype == torch.float32 and s["image"].shape == (1, X, Y, Z)
    assert s["mask"].dtype == torch.bool and s["mask"].shape == (1, X, Y, Z)
    assert s["labels"].dtype == torch.int64 and s["labels"].shape == (1, X, Y, Z)
    assert s["affine"].dtype == torch.float64 and s["affine"].shape == (4, 4)
    assert np.allclose(s["affine"].numpy(), fi.affine)
    seg = nib.load(ref["rows"][0]["seg"])
    assert s["coords"].dtype == torch.float32 and s["coords"].shape == (3, *seg.shape[:3])
    assert np.allclose(s["coords_affine"].numpy(), seg.affine)
    assert np.array_equal(s["image"][0].numpy(), fi.get_fdata().astype(np.float32))
    assert set(torch.unique(s["labels"]).tolist()) <= {0, 1, 2, 3, 4}
    assert bool((s["labels"][s["mask"]] > 0).all())


def test_fixed_shape_batches_and_affine(ref):
    shape = (20, 17, 9)
    ds = FlattenedCohort(ref["out"], shape=shape)
    full = FlattenedCohort(ref["out"])
    batch = next(iter(torch.utils.data.DataLoader(ds, batch_size=len(ds))))
    assert batch["image"].shape == (len(ds), 1, *shape)
    assert batch["mask"].shape == (len(ds), 1, *shape) and batch["affine"].shape == (len(ds), 4, 4)
    assert batch["id"] == ref["ids"]
    # The adjusted affine keeps voxel positions: a voxel of the crop lies where the same
    # data sat in the full volume.
    a, b = ds[0], full[0]
    i = np.argwhere(a["mask"][0].numpy())[0]
    w = a["affine"].numpy() @ np.r_[i, 1.0]
    j = np.linalg.solve(b["affine"].numpy(), w)[:3].round().astype(int)
    assert a["image"][0][tuple(i)] == b["image"][0][tuple(j)]


def test_crop_or_pad_offsets():
    a = np.arange(5 * 6 * 7).reshape(5, 6, 7)
    for shape in [(3, 6, 9), (8, 2, 7), (1, 1, 1)]:
        o, off = crop_or_pad(a, shape, -1)
        for idx in np.ndindex(*shape):
            old = np.array(idx) + off
            inside = np.all(old >= 0) and np.all(old < a.shape)
            assert o[idx] == (a[tuple(old)] if inside else -1)


def test_flatten_transform_caches(ref, tmp_path):
    cache = tmp_path / "cache"
    shutil.copytree(os.path.join(ref["out"], subjects.MESH_CACHE), cache / subjects.MESH_CACHE)
    t = FlattenTransform(cache, target_tets=800, solver_options={"max_iter": 150},
                         shape=(24, 24, 12))
    row = ref["rows"][0]
    s1 = t(row["seg"], row["image"])
    assert s1["id"] == row["id"] and s1["image"].shape == (1, 24, 24, 12)
    d = t.result_dir(row["seg"], row["image"])
    mt = os.path.getmtime(os.path.join(d, "metrics.json"))
    s2 = t({"seg": row["seg"], "image": row["image"], "id": "other"})
    assert os.path.getmtime(os.path.join(d, "metrics.json")) == mt      # cache hit
    assert s2["id"] == "other"
    for k in ("image", "mask", "labels", "affine"):
        assert torch.equal(s1[k], s2[k])
    with pytest.raises(FileNotFoundError, match="does not exist"):
        t(str(tmp_path / "missing_seg.nii.gz"))


def _one_subject(ref, root, sid_as=None):
    sid = ref["ids"][0]
    shutil.copytree(os.path.join(ref["out"], sid), os.path.join(root, sid_as or sid))
    return sid_as or sid


def test_truncated_output_names_subject_and_file(ref, tmp_path):
    """A truncated flat_image.nii.gz raises an InputError naming the subject and the file,
    directly and from a DataLoader worker (not a bare EOFError)."""
    from torch_flatten.errors import InputError

    sid = _one_subject(ref, tmp_path)
    path = tmp_path / sid / "flat_image.nii.gz"
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    ds = FlattenedCohort(tmp_path, ids=[sid])
    with pytest.raises(InputError, match=f"'{sid}'.*flat_image.nii.gz") as e:
        ds[0]
    assert e.value.path == str(path)
    loader = torch.utils.data.DataLoader(ds, batch_size=1, num_workers=1)
    with pytest.raises(InputError, match="flat_image.nii.gz"):
        next(iter(loader))


def test_escaped_ids_of_summary_are_served_raw(ref, tmp_path):
    """summary.csv escapes an id such as -2-3 ('-2-3, a spreadsheet-safe cell); the
    Dataset serves the real id and folder."""
    sid = _one_subject(ref, tmp_path, "-2-3")
    rec = summary.subject_record(subjects.Subject(sid, "x"), "ok", out=str(tmp_path))
    summary.write_summary(str(tmp_path), [rec], summary.cohort_stats([rec], 1.0, 1))
    assert (tmp_path / "summary.csv").read_text().splitlines()[1].startswith("'-2-3,")
    ds = FlattenedCohort(tmp_path)
    assert ds.ids == ["-2-3"] and ds[0]["id"] == "-2-3"
