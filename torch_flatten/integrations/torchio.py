"""A TorchIO transform that flattens a placenta: :class:`FlattenPlacenta`.

Needs TorchIO (``pip install "torch_flatten[torchio]"``).  Example::

    import torchio as tio
    from torch_flatten.integrations.torchio import FlattenPlacenta

    subject = tio.Subject(seg=tio.LabelMap("sub01_seg.nii.gz"),
                          image=tio.ScalarImage("sub01_image.nii.gz"))
    flat = FlattenPlacenta("flat_cache", shape=(96, 96, 32))(subject)
    flat.image         # tio.ScalarImage (C, X, Y, Z) float32, flat.image.affine: template mm
    flat.seg           # tio.LabelMap (1, X, Y, Z) uint8: the placenta mask in the template
    flat.flat_labels   # tio.LabelMap (1, X, Y, Z) int64: 1 fetal, 2 maternal, 3 rim, 4 inside
"""
from __future__ import annotations

import os

import torch

from . import require, stage_volume, subject_id

tio = require("torchio", "torchio")      # a clear ImportError (naming the extra)

__all__ = ["FlattenPlacenta"]


class FlattenPlacenta(tio.Transform):
    """Flatten the placenta of a ``tio.Subject`` onto the two-plane template.

    ``subject[seg]`` is the segmentation (a ``LabelMap``), ``subject[image]`` the optional
    image (a ``ScalarImage``; absent: the mask is flattened alone).  An image that is not
    loaded yet is flattened from its file; a loaded one (after other transforms) from its
    voxels and affine, written once to ``<cache_dir>/.inputs/``.

    The returned subject holds, on the template grid with its affine (template voxel ->
    template mm, fetal side at z = +h), after ``shape`` crop / pad if given:

    * ``subject[seg]``: the placenta mask, ``LabelMap`` (1, X, Y, Z) uint8;
    * ``subject[image]``: the flattened image, ``ScalarImage`` (C, X, Y, Z) float32;
    * ``subject[labels]``: ``LabelMap`` (1, X, Y, Z) int64: 0 outside, 1 fetal,
      2 maternal, 3 rim, 4 interior;
    * ``subject["flatten_dir"]``: the cached result folder (``metrics.json``, ...).

    Parameters
    ----------
    cache_dir : the cache folder (:class:`~torch_flatten.data.FlattenTransform`).
    seg, image, labels : image names in the subject.
    **options : :class:`~torch_flatten.data.FlattenTransform` options (``target_tets``,
        ``lam``, ``solver_options``, ``shape``, ``threshold``, ``device``, ...);
        ``coords`` is not served here (it lives on the input grid: read it from
        ``flatten_dir``).

    Results are cached as :class:`~torch_flatten.data.FlattenTransform` caches them.
    """

    def __init__(self, cache_dir, *, seg="seg", image="image", labels="flat_labels",
                 **options):
        if options.get("coords"):
            raise ValueError("coords=True is not served by the TorchIO transform; read "
                             "coords.nii.gz from subject['flatten_dir']")
        # The flattened volumes replace the inputs whole: include / exclude do not apply.
        super().__init__(copy=True)
        from ..data import FlattenTransform

        self.flatten = FlattenTransform(cache_dir, **options)
        self.seg_name, self.image_name, self.labels_name = seg, image, labels
        self.args_names = ["cache_dir", "seg", "image", "labels"]
        self.cache_dir, self.seg, self.image, self.labels = (self.flatten.cache_dir, seg,
                                                             image, labels)

    def _source(self, img, kind):
        """A file path for a tio image, and the file name it came from."""
        path = img.path if isinstance(img.path, (str, os.PathLike)) else None
        if path is not None and not img._loaded:
            return os.fspath(path), os.fspath(path)
        data = img.data.detach().cpu().numpy()
        if kind == "seg" and data.shape[0] != 1:
            raise ValueError(f"{self.seg_name!r}: a segmentation must have one channel, got "
                             f"shape {tuple(data.shape)}")
        data = data[0] if data.shape[0] == 1 else data.transpose(1, 2, 3, 0)
        return (stage_volume(self.flatten.cache_dir, data, img.affine, kind),
                os.fspath(path) if path is not None else None)

    def apply_transform(self, subject):
        if self.seg_name not in subject:
            raise KeyError(f"{self.seg_name!r} (the segmentation) is not in the subject "
                           f"(images: {list(subject.get_images_names())})")
        seg_img = subject[self.seg_name]
        img = subject.get(self.image_name)
        if img is not None and seg_img.spatial_shape != img.spatial_shape:
            raise ValueError(f"{self.image_name!r}: spatial shape {img.spatial_shape} "
                             f"differs from the segmentation's {seg_img.spatial_shape}")
        seg, seg_file = self._source(seg_img, "seg")
        image = self._source(img, "image")[0] if img is not None else None
        sid = subject.get("id") or subject_id(seg_file or seg)
        s = self.flatten(seg, image, id=sid)
        affine = s["affine"].numpy()
        subject[self.seg_name] = tio.LabelMap(tensor=s["mask"].to(torch.uint8), affine=affine)
        subject[self.labels_name] = tio.LabelMap(tensor=s["labels"], affine=affine)
        if img is not None:
            subject[self.image_name] = tio.ScalarImage(tensor=s["image"], affine=affine)
        subject["flatten_dir"] = self.flatten.result_dir(seg, image)
        subject.update_attributes()
        return subject
