"""A MONAI dictionary transform that flattens a placenta: :class:`FlattenPlacentad`.

Needs MONAI (``pip install "torch_flatten[monai]"``).  Example::

    from monai.transforms import Compose, LoadImaged
    from torch_flatten.integrations.monai import FlattenPlacentad

    pipe = Compose([LoadImaged(keys=["seg", "image"], ensure_channel_first=True),
                    FlattenPlacentad(keys=["seg", "image"], cache_dir="flat_cache",
                                     shape=(96, 96, 32))])
    d = pipe({"seg": "sub01_seg.nii.gz", "image": "sub01_image.nii.gz"})
    d["image"]         # MetaTensor (C, X, Y, Z) float32, d["image"].affine: template mm
    d["seg"]           # MetaTensor (1, X, Y, Z) uint8: the placenta mask in the template
    d["flat_labels"]   # MetaTensor (1, X, Y, Z) int64: 1 fetal, 2 maternal, 3 rim, 4 inside
"""
from __future__ import annotations

import os

import numpy as np
import torch

from . import require, stage_volume, subject_id

require("monai", "monai")      # a clear ImportError (naming the extra) first
from monai.config import KeysCollection  # noqa: E402
from monai.data import MetaTensor  # noqa: E402
from monai.transforms import MapTransform  # noqa: E402

__all__ = ["FlattenPlacentad"]


class FlattenPlacentad(MapTransform):
    """Flatten the placenta of a MONAI data dictionary onto the two-plane template.

    The first key is the segmentation, the optional second the image.  Each value may be
    a file path (flattened from the file, as :class:`torch_flatten.data.FlattenTransform`
    would) or an in-memory volume as ``LoadImaged`` gives it: a ``MetaTensor`` with its
    affine, or an array / tensor with ``<key>_meta_dict["affine"]`` beside it.  Volumes
    are channel-first ``(C, X, Y, Z)`` (``ensure_channel_first=True``; the segmentation
    has one channel) or ``(X, Y, Z)``.

    Outputs, all ``MetaTensor`` on the template grid with its affine (template voxel ->
    template mm, fetal side at z = +h), after ``shape`` crop / pad if given:

    * ``d[seg_key]``: the placenta mask, (1, X, Y, Z) uint8 (0/1);
    * ``d[image_key]``: the flattened image, (C, X, Y, Z) float32 (C = frames), when the
      image key is present;
    * ``d[labels_key]``: the labels, (1, X, Y, Z) int64: 0 outside, 1 fetal, 2 maternal,
      3 rim, 4 interior;
    * ``d[coords_key]`` with ``coords=True``: (3, X0, Y0, Z0) float32 template mm of every
      input voxel (NaN outside), on the input grid, with the input affine;
    * ``d["flatten_dir"]``: the cached result folder (``metrics.json`` and the rest of
      docs/outputs.md).

    Parameters
    ----------
    keys : ``"seg"`` or ``(seg_key, image_key)``.
    cache_dir : the cache folder (:class:`~torch_flatten.data.FlattenTransform`).
    labels_key, coords_key : output keys of the labels and the coordinate map.
    allow_missing_keys : the image key may be absent (the mask is flattened alone).
    **options : :class:`~torch_flatten.data.FlattenTransform` options (``target_tets``,
        ``lam``, ``solver_options``, ``shape``, ``coords``, ``threshold``, ``device``,
        ...).

    Results are cached as :class:`~torch_flatten.data.FlattenTransform` caches them: a
    second call on the same content (another epoch, another worker) reads the result.
    """

    def __init__(self, keys: KeysCollection, cache_dir, *, labels_key="flat_labels",
                 coords_key="flat_coords", allow_missing_keys=False, **options):
        super().__init__(keys, allow_missing_keys)
        if len(self.keys) not in (1, 2):
            raise ValueError(f"keys must be (seg_key,) or (seg_key, image_key), got "
                             f"{self.keys}")
        from ..data import FlattenTransform

        self.flatten = FlattenTransform(cache_dir, **options)
        self.labels_key, self.coords_key = labels_key, coords_key

    def _source(self, d, key, kind, spatial=None):
        """A file path for ``d[key]``, and the spatial shape and file name it has."""
        v = d[key]
        if isinstance(v, (str, os.PathLike)):
            return os.fspath(v), None, os.fspath(v)
        meta = getattr(v, "meta", None) or d.get(f"{key}_meta_dict") or {}
        affine = getattr(v, "affine", None) if isinstance(v, MetaTensor) else None
        if affine is None:
            affine = meta.get("affine")
        if affine is None:
            raise ValueError(f"{key!r}: an array needs its affine (a MetaTensor, or "
                             f"d['{key}_meta_dict']['affine']); load it with LoadImaged")
        arr = v.detach().cpu().numpy() if isinstance(v, torch.Tensor) else np.asarray(v)
        if arr.ndim == 4:
            if kind == "seg" and arr.shape[0] != 1:
                raise ValueError(f"{key!r}: a segmentation must have one channel, got shape "
                                 f"{tuple(arr.shape)} (channel first)")
            arr = arr[0] if arr.shape[0] == 1 else np.moveaxis(arr, 0, -1)
        elif arr.ndim != 3:
            raise ValueError(f"{key!r}: expected (C, X, Y, Z) or (X, Y, Z), got shape "
                             f"{tuple(arr.shape)}")
        if spatial is not None and tuple(arr.shape[:3]) != tuple(spatial):
            raise ValueError(f"{key!r}: spatial shape {tuple(arr.shape[:3])} differs from "
                             f"the segmentation's {tuple(spatial)}; volumes must be "
                             "channel first (LoadImaged(..., ensure_channel_first=True))")
        name = meta.get("filename_or_obj")
        path = stage_volume(self.flatten.cache_dir, arr, np.asarray(affine), kind)
        return path, arr.shape[:3], (os.fspath(name) if name else None)

    def __call__(self, data):
        d = dict(data)
        seg_key = self.keys[0]
        image_key = self.keys[1] if len(self.keys) == 2 else None
        if seg_key not in d:
            raise KeyError(f"{seg_key!r} (the segmentation) is not in the data")
        seg, spatial, seg_name = self._source(d, seg_key, "seg")
        image = image_name = None
        if image_key is not None:
            if image_key in d:
                image, _, image_name = self._source(d, image_key, "image", spatial)
            elif not self.allow_missing_keys:
                raise KeyError(f"{image_key!r} (the image) is not in the data; pass "
                               "allow_missing_keys=True to flatten the mask alone")
        sid = d.get("id") or subject_id(seg_name or seg)
        s = self.flatten(seg, image, id=sid)
        rdir = self.flatten.result_dir(seg, image)
        affine = s["affine"]

        def meta(name):
            # SaveImaged names its files after filename_or_obj.
            m = {"flatten_dir": rdir, "subject_id": s["id"]}
            if name:
                m["filename_or_obj"] = name
            return m

        d[seg_key] = MetaTensor(s["mask"].to(torch.uint8), affine=affine, meta=meta(seg_name))
        d[self.labels_key] = MetaTensor(s["labels"], affine=affine, meta=meta(seg_name))
        if image is not None and "image" in s:
            d[image_key] = MetaTensor(s["image"], affine=affine, meta=meta(image_name))
        if "coords" in s:
            d[self.coords_key] = MetaTensor(s["coords"], affine=s["coords_affine"],
                                            meta=meta(seg_name))
        d["flatten_dir"] = rdir
        return d
