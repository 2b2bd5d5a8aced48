"""FlattenedCohort (Dataset over a cohort output) and FlattenTransform (on the fly, cached).

Reuses the session cohort ``ref`` of tests/cohort_fixtures.py and its mesh cache.
"""
import os
import shutil

import nibabel as nib
import numpy as np
import pytest
import torch

from torch_flatten import cohort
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
    shutil.copytree(os.path.join(ref["out"], cohort.MESH_CACHE), cache / cohort.MESH_CACHE)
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
