"""The MONAI and TorchIO adapters (torch_flatten.integrations), against the real libraries.

One small phantom is flattened once by :class:`FlattenTransform` (the reference); the
adapters must return the same volumes with the same template affine, from file paths
(a cache hit on the reference) and from in-memory volumes (staged as NIfTI, then cached
the same way).
"""
import os
import subprocess
import sys

import nibabel as nib
import numpy as np
import pytest
import torch

from torch_flatten.data import FlattenTransform

monai = pytest.importorskip("monai")
tio = pytest.importorskip("torchio")

from torch_flatten.integrations.monai import FlattenPlacentad  # noqa: E402
from torch_flatten.integrations.torchio import FlattenPlacenta  # noqa: E402

OPTIONS = {"target_tets": 1500, "solver_options": {"max_iter": 40}}


def _results(cache):
    """Result folders in a cache (one per flattening)."""
    return sorted(n for n in os.listdir(cache) if not n.startswith("."))


@pytest.fixture(scope="module")
def ref(tmp_path_factory):
    from torch_flatten.phantoms import make_phantom, write_phantom

    tmp = tmp_path_factory.mktemp("integrations")
    p = write_phantom(make_phantom("bowl", seed=3, scale=0.55), str(tmp / "in"), "sub07")
    cache = str(tmp / "cache")
    t = FlattenTransform(cache, **OPTIONS)
    sample = t(p["seg"], p["image"])
    d = t.result_dir(p["seg"], p["image"])
    return {"seg": p["seg"], "image": p["image"], "cache": cache, "sample": sample,
            "dir": d, "mtime": os.path.getmtime(os.path.join(d, "metrics.json")),
            "tmp": tmp}


def _same_as_ref(ref, image, mask, labels, affine):
    s = ref["sample"]
    assert torch.equal(torch.as_tensor(image), s["image"])
    assert torch.equal(torch.as_tensor(mask).bool(), s["mask"])
    assert torch.equal(torch.as_tensor(labels), s["labels"])
    np.testing.assert_allclose(np.asarray(affine, np.float64), s["affine"].numpy(),
                               rtol=0, atol=1e-9)


def test_monai_paths_hit_the_transform_cache(ref):
    t = FlattenPlacentad(keys=["seg", "image"], cache_dir=ref["cache"], **OPTIONS)
    before = _results(ref["cache"])
    d = t({"seg": ref["seg"], "image": ref["image"], "age": 31})
    assert _results(ref["cache"]) == before            # nothing flattened again
    assert os.path.getmtime(os.path.join(ref["dir"], "metrics.json")) == ref["mtime"]
    from monai.data import MetaTensor
    for k in ("seg", "image", "flat_labels"):
        assert isinstance(d[k], MetaTensor) and d[k].ndim == 4
    assert d["seg"].dtype == torch.uint8 and d["flat_labels"].dtype == torch.int64
    assert d["image"].dtype == torch.float32
    _same_as_ref(ref, d["image"].as_tensor(), d["seg"].as_tensor(),
                 d["flat_labels"].as_tensor(), d["image"].affine)
    # The template affine is the one of the result's NIfTI files.
    fi = nib.load(os.path.join(ref["dir"], "flat_image.nii.gz"))
    np.testing.assert_allclose(d["seg"].affine.numpy(), fi.affine, atol=1e-9)
    assert d["flatten_dir"] == ref["dir"] and d["age"] == 31
    assert d["seg"].meta["filename_or_obj"] == ref["seg"]


def test_monai_loaded_metatensors_share_the_files_cache(ref):
    """LoadImaged MetaTensors (float32 seg, channel first) are staged as NIfTI with the
    voxels and affine of the files; here that is the phantom's NIfTI content exactly, so
    the flattening of the files is found and nothing is flattened again."""
    from monai.transforms import Compose, LoadImaged

    from torch_flatten.cohort_cache import content_sha256

    pipe = Compose([LoadImaged(keys=["seg", "image"], ensure_channel_first=True,
                               image_only=True),
                    FlattenPlacentad(keys=["seg", "image"], cache_dir=ref["cache"],
                                     **OPTIONS)])
    before = _results(ref["cache"])
    d = pipe({"seg": ref["seg"], "image": ref["image"]})
    staged = {n.split("_")[1][:-7]: os.path.join(ref["cache"], ".inputs", n)
              for n in os.listdir(os.path.join(ref["cache"], ".inputs"))}
    assert sorted(staged) == ["image", "seg"]
    src = nib.load(ref["seg"])
    assert np.asarray(nib.load(staged["seg"]).dataobj).dtype == np.uint8   # not float32
    assert content_sha256(staged["seg"]) == content_sha256(ref["seg"])
    assert content_sha256(staged["image"]) == content_sha256(ref["image"])
    assert _results(ref["cache"]) == before
    _same_as_ref(ref, d["image"].as_tensor(), d["seg"].as_tensor(),
                 d["flat_labels"].as_tensor(), d["image"].affine)
    assert d["seg"].meta["subject_id"] == "sub07"          # the id from the file name
    assert d["seg"].shape[1:] != src.shape                  # the template grid, not the input


def test_changed_image_in_memory_is_flattened_and_torchio_shares_it(ref):
    """An image changed in memory (x2) is staged and flattened anew (the mesh is reused):
    its flat image is twice the reference (resampling is linear), the labels are the
    same; TorchIO's loaded subject with the same change finds that result."""
    from monai.transforms import Compose, LoadImaged, Lambdad

    pipe = Compose([LoadImaged(keys=["seg", "image"], ensure_channel_first=True,
                               image_only=True),
                    Lambdad(keys="image", func=lambda x: x * 2),
                    FlattenPlacentad(keys=["seg", "image"], cache_dir=ref["cache"],
                                     **OPTIONS)])
    before = _results(ref["cache"])
    d = pipe({"seg": ref["seg"], "image": ref["image"]})
    after = _results(ref["cache"])
    assert len(after) == len(before) + 1
    s = ref["sample"]
    assert torch.equal(d["flat_labels"].as_tensor(), s["labels"])
    np.testing.assert_allclose(d["image"].as_tensor().numpy(), 2 * s["image"].numpy(),
                               rtol=1e-5, atol=1e-4)
    assert float(s["image"].abs().max()) > 0

    subject = tio.Subject(seg=tio.LabelMap(ref["seg"]), image=tio.ScalarImage(ref["image"]))
    subject.load()
    subject["image"].set_data(subject["image"].data * 2)
    out = FlattenPlacenta(ref["cache"], **OPTIONS)(subject)
    assert _results(ref["cache"]) == after                  # the same staged inputs
    assert torch.equal(out["image"].data, d["image"].as_tensor())
    assert torch.equal(out["flat_labels"].data, d["flat_labels"].as_tensor())
    assert subject["seg"].data.shape[1:] == nib.load(ref["seg"]).shape   # input untouched


def test_torchio_paths_hit_the_cache_and_return_tio_images(ref):
    subject = tio.Subject(seg=tio.LabelMap(ref["seg"]), image=tio.ScalarImage(ref["image"]),
                          age=31)
    before = _results(ref["cache"])
    out = FlattenPlacenta(ref["cache"], **OPTIONS)(subject)
    assert _results(ref["cache"]) == before
    assert isinstance(out["seg"], tio.LabelMap) and isinstance(out["image"], tio.ScalarImage)
    assert isinstance(out["flat_labels"], tio.LabelMap)
    assert out["seg"].data.dtype == torch.uint8 and out["flat_labels"].data.dtype == torch.int64
    _same_as_ref(ref, out["image"].data, out["seg"].data, out["flat_labels"].data,
                 out["image"].affine)
    np.testing.assert_allclose(out["seg"].affine, ref["sample"]["affine"].numpy(), atol=1e-9)
    assert out["flatten_dir"] == ref["dir"] and out["age"] == 31
    # Later TorchIO transforms work on the flattened subject.
    padded = tio.CropOrPad((8, 8, 4))(out)
    assert padded["flat_labels"].shape == (1, 8, 8, 4)


def test_adapters_refuse_bad_inputs(ref):
    from monai.data import MetaTensor

    t = FlattenPlacentad(keys=["seg", "image"], cache_dir=ref["cache"], **OPTIONS)
    seg = nib.load(ref["seg"])
    arr = np.asarray(seg.dataobj)
    with pytest.raises(ValueError, match="affine"):
        t({"seg": arr[None], "image": ref["image"]})
    # An image that is not channel first: its spatial shape differs from the seg's.
    img4 = np.stack([arr, arr], -1).astype(np.float32)
    with pytest.raises(ValueError, match="ensure_channel_first"):
        t({"seg": MetaTensor(arr[None], affine=seg.affine),
           "image": MetaTensor(img4, affine=seg.affine)})
    with pytest.raises(KeyError, match="allow_missing_keys"):
        t({"seg": ref["seg"]})
    with pytest.raises(ValueError, match="coords"):
        FlattenPlacenta(ref["cache"], coords=True)


@pytest.mark.parametrize("mod", ["monai", "torchio"])
def test_missing_library_names_the_extra(mod, monkeypatch):
    import importlib

    # A None entry makes the import fail as if the library were not installed.
    monkeypatch.setitem(sys.modules, mod, None)
    monkeypatch.delitem(sys.modules, f"torch_flatten.integrations.{mod}")
    with pytest.raises(ImportError, match=rf'pip install "torch_flatten\[{mod}\]"'):
        importlib.import_module(f"torch_flatten.integrations.{mod}")
    monkeypatch.undo()              # the adapter modules of this process are restored
    assert sys.modules[f"torch_flatten.integrations.{mod}"].__name__.endswith(mod)


@pytest.mark.slow          # a fresh interpreter importing torch: 5-20 s here
def test_importing_torch_flatten_imports_neither_library():
    code = ("import sys, torch_flatten, torch_flatten.data, torch_flatten.integrations\n"
            "bad = [m for m in sys.modules if m.split('.')[0] in ('monai', 'torchio')]\n"
            "assert not bad, bad\nprint('ok')\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                       timeout=300)
    assert r.returncode == 0 and r.stdout.strip() == "ok", r.stderr
