"""Flattened placentas for training pipelines: a Dataset over a cohort output folder and
an on-the-fly transform with an on-disk cache.

Sample dict (both :class:`FlattenedCohort` and :class:`FlattenTransform` return it)::

    {
      "id":     str,                                   # subject id
      "image":  (C, X, Y, Z) float32 tensor,           # flat_image; C = frames (1 for 3D)
      "mask":   (1, X, Y, Z) bool tensor,              # flat_mask
      "labels": (1, X, Y, Z) int64 tensor,             # flat_labels: 0 outside, 1 fetal,
                                                       #   2 maternal, 3 rim, 4 interior
      "affine": (4, 4) float64 tensor,                 # template voxel index -> template mm
                                                       #   (adjusted for crop / pad)
      "coords": (3, X0, Y0, Z0) float32 tensor,        # only with coords=True: template mm
                                                       #   of every input voxel, NaN outside
      "coords_affine": (4, 4) float64 tensor,          # only with coords=True: input grid
    }

``shape=(X, Y, Z)`` crops / zero-pads the template volumes symmetrically about their
centre to a fixed size, so the default ``DataLoader`` collate can stack them (``coords``
keeps the subject's input grid; pass ``coords_shape`` to crop / pad it too).
"""
from __future__ import annotations

import csv
import hashlib
import json
import os
import zlib

import numpy as np
import torch

from .errors import InputError

__all__ = ["FlattenedCohort", "FlattenTransform", "load_sample", "crop_or_pad",
           "SampleReadError", "SAMPLE_FILES"]

#: The files of a subject folder that :func:`load_sample` reads (``coords.nii.gz`` too
#: when asked for).
SAMPLE_FILES = ("flat_image.nii.gz", "flat_mask.nii.gz", "flat_labels.nii.gz",
                "metrics.json")


def crop_or_pad(arr, shape, fill=0):
    """Crop / pad the last three axes of ``arr`` symmetrically about the centre to
    ``shape``.  Returns ``(out, offset)`` with ``offset`` (3,) the old index of new
    index 0 (negative where padded): ``old = new + offset``."""
    arr = np.asarray(arr)
    lead = arr.shape[:-3]
    old = np.array(arr.shape[-3:])
    new = np.array([int(s) for s in shape])
    if new.shape != (3,) or np.any(new < 1):
        raise ValueError(f"shape must be three positive sizes, got {shape}")
    offset = (old - new) // 2
    out = np.full(lead + tuple(new), fill, dtype=arr.dtype)
    src, dst = [], []
    for o, n, s in zip(offset.tolist(), new.tolist(), old.tolist()):
        a, b = max(o, 0), min(s, o + n)           # old index range kept
        src.append(slice(a, b))
        dst.append(slice(a - o, b - o))
    out[(Ellipsis, *dst)] = arr[(Ellipsis, *src)]
    return out, offset


def _shifted_affine(affine, offset):
    t = np.eye(4)
    t[:3, 3] = offset
    return np.asarray(affine, np.float64) @ t


class SampleReadError(InputError):
    """A file of a flattened subject that cannot be read (truncated, corrupt); ``path``
    names the file, the message the subject.

    It can be rebuilt from its message alone, so a DataLoader worker's copy of it is
    raised as this class in the main process (not as a bare ``RuntimeError``)."""

    def __init__(self, path, problem=None):
        if problem is None:       # rebuilt from str(err), as torch's ExceptionWrapper does
            ValueError.__init__(self, path)
            self.path, self.problem = str(path), str(path)
        else:
            super().__init__(path, problem)

    def __reduce__(self):
        return type(self), (self.path, self.problem)


def load_sample(subject_dir, sid=None, *, coords=False, shape=None, coords_shape=None,
                image=True):
    """Read one subject folder (layout of docs/outputs.md) as the sample dict (module
    docstring).

    Raises
    ------
    SampleReadError : a file that is missing, truncated or corrupt (an
        :class:`~torch_flatten.errors.InputError` naming the subject and the file).
    """
    import nibabel as nib

    sid = sid if sid is not None else os.path.basename(os.path.normpath(subject_dir))

    def read(name):
        path = os.path.join(subject_dir, name)
        try:
            img = nib.load(path)
            # Read the voxels here: a truncated .nii.gz only fails when its data is read.
            return np.asarray(img.dataobj), np.asarray(img.affine, np.float64)
        except (OSError, EOFError, ValueError, zlib.error,
                nib.filebasedimages.ImageFileError) as exc:
            raise SampleReadError(path, f"subject {sid!r}: cannot read {name} "
                                        f"({type(exc).__name__}: {exc}); the file is "
                                        "truncated or corrupt: rerun the cohort on this "
                                        "subject") from None

    mask, affine = read("flat_mask.nii.gz")
    labels, _ = read("flat_labels.nii.gz")
    mask = mask.astype(bool)[None]
    labels = labels.astype(np.int64)[None]
    sample = {"id": sid}
    if image:
        img, _ = read("flat_image.nii.gz")
        img = img.astype(np.float32)
        img = img[None] if img.ndim == 3 else np.moveaxis(img, 3, 0)
    if shape is not None:
        mask, off = crop_or_pad(mask, shape, False)
        labels, _ = crop_or_pad(labels, shape, 0)
        if image:
            img, _ = crop_or_pad(img, shape, 0.0)
        affine = _shifted_affine(affine, off)
    if image:
        sample["image"] = torch.from_numpy(np.ascontiguousarray(img, np.float32))
    sample["mask"] = torch.from_numpy(np.ascontiguousarray(mask))
    sample["labels"] = torch.from_numpy(np.ascontiguousarray(labels))
    sample["affine"] = torch.from_numpy(affine)
    if coords:
        c, caff = read("coords.nii.gz")
        c = np.moveaxis(c.astype(np.float32).reshape(c.shape[:3] + (3,)), 3, 0)
        if coords_shape is not None:
            c, off = crop_or_pad(c, coords_shape, np.nan)
            caff = _shifted_affine(caff, off)
        sample["coords"] = torch.from_numpy(np.ascontiguousarray(c, np.float32))
        sample["coords_affine"] = torch.from_numpy(caff)
    return sample


def _status(d):
    """``ok`` or ``suspect`` from a subject folder's metrics.json (unreadable: ``ok``, so
    that the read error surfaces when the sample is loaded, naming the file)."""
    from .cohort_cache import status_of
    try:
        with open(os.path.join(d, "metrics.json")) as fh:
            metrics = json.load(fh)
    except (OSError, ValueError):
        return "ok"
    return status_of(metrics if isinstance(metrics, dict) else {})


def _complete(d, coords):
    need = SAMPLE_FILES + (("coords.nii.gz",) if coords else ())
    return all(os.path.isfile(os.path.join(d, f)) for f in need)


class FlattenedCohort(torch.utils.data.Dataset):
    """Flattened subjects of a cohort output folder (``scripts/flatten_cohort.py``).

    Parameters
    ----------
    root : the cohort's ``--out`` folder.
    ids : subject ids to serve (default: every ``ok`` row of ``summary.csv``, or, without
        one, every sub-folder holding a complete result that is not ``suspect``), in
        sorted order.
    include_suspect : also serve the subjects the quality check flagged ``suspect``
        (:mod:`torch_flatten.qc`; by default they are left out).
    coords : also serve the coordinate maps (``coords``, ``coords_affine``).
    shape : fixed (X, Y, Z) crop / pad of the template volumes (for batching).
    coords_shape : fixed crop / pad of ``coords``.
    image : serve ``image`` (False: masks and labels only, faster).
    transform : callable applied to each sample dict.
    grid : a common :class:`~torch_flatten.atlas.AtlasGrid` (``build_atlas(...).grid``,
        :func:`~torch_flatten.atlas.common_grid` or ``AtlasGrid.load(atlas_dir)``): serve
        every subject resampled onto it, as :func:`torch_flatten.atlas.load_aligned`
        (same shape for all, aligned in its frame, the values of the atlas stack;
        docs/atlas.md); not with ``shape`` / ``coords_shape``.

    ``ds[i]`` is the sample dict of the module docstring.
    """

    def __init__(self, root, ids=None, *, coords=False, shape=None, coords_shape=None,
                 image=True, transform=None, include_suspect=False, grid=None):
        if grid is not None and (shape is not None or coords_shape is not None):
            from .errors import ArgumentError
            raise ArgumentError("grid", "not with shape / coords_shape: the grid fixes "
                                        "the shape")
        self.grid = grid
        self.root = os.path.abspath(os.fspath(root))
        if not os.path.isdir(self.root):
            raise FileNotFoundError(f"{self.root}: no such cohort folder")
        served = ("ok", "suspect") if include_suspect else ("ok",)
        if ids is None:
            from .cohort_summary import csv_unescape
            summary = os.path.join(self.root, "summary.csv")
            if os.path.isfile(summary):
                with open(summary, newline="") as fh:    # ids such as -2-3 are escaped
                    ids = [csv_unescape(r["id"]) for r in csv.DictReader(fh)
                           if r.get("status") in served]
            else:
                ids = [n for n in os.listdir(self.root) if not n.startswith(".")
                       and os.path.isdir(os.path.join(self.root, n))]
                ids = [n for n in ids if _complete(os.path.join(self.root, n), coords)
                       and _status(os.path.join(self.root, n)) in served]
        ids = sorted(str(i) for i in ids)
        for sid in ids:
            d = os.path.join(self.root, sid)
            if os.path.sep in sid or sid in ("", ".", "..") or not _complete(d, coords):
                raise FileNotFoundError(f"{d}: not a complete flattened subject")
        self.ids = ids
        self.coords, self.shape, self.coords_shape = coords, shape, coords_shape
        self.image, self.transform = image, transform

    def __len__(self):
        return len(self.ids)

    def __getitem__(self, i):
        sid = self.ids[i]
        if self.grid is not None:
            from .atlas import load_aligned
            s = load_aligned(os.path.join(self.root, sid), self.grid, sid,
                             coords=self.coords, image=self.image)
        else:
            s = load_sample(os.path.join(self.root, sid), sid, coords=self.coords,
                            shape=self.shape, coords_shape=self.coords_shape,
                            image=self.image)
        return self.transform(s) if self.transform is not None else s

    def metrics(self, i):
        """The subject's metrics.json as a dict."""
        path = os.path.join(self.root, self.ids[i], "metrics.json")
        try:
            with open(path) as fh:
                return json.load(fh)
        except (OSError, ValueError) as exc:
            raise SampleReadError(path, f"subject {self.ids[i]!r}: cannot read metrics.json "
                                        f"({exc})") from None


class FlattenTransform:
    """Flatten a subject on the fly: ``(seg path, image path) -> sample dict``, cached.

    The result folder is ``<cache_dir>/<key>/`` with ``key`` the sha256 of the inputs'
    content and the options, and the mesh is cached in ``<cache_dir>/.mesh_cache/`` by
    the segmentation's content, so a second call (another epoch, another process) reads
    the cached result and a rerun after deleting results reuses the same mesh.
    Concurrent calls on the same subject (DataLoader workers) are safe: results are
    written to a staged folder and renamed into place.

    Parameters
    ----------
    cache_dir : folder for cached results.
    label, lam, target_tets, voxel_size, h, solver_options, preview : as
        :func:`torch_flatten.pipeline.flatten_subject`.
    threshold : binarise a probability-map segmentation at this value (as the cohort
        runner's ``--threshold``).
    device : solver / resampling device.
    coords, shape, coords_shape, image : as :class:`FlattenedCohort`.

    Call as ``t(seg, image=None, id=None)`` or ``t({"seg": ..., "image": ..., "id": ...})``.
    """

    def __init__(self, cache_dir, *, label=None, lam=1.0, target_tets=6500, voxel_size=None,
                 h=None, solver_options=None, preview=False, device="cpu", coords=False,
                 shape=None, coords_shape=None, image=True, threshold=None):
        from .cohort_cache import CohortOptions

        self.cache_dir = os.path.abspath(os.fspath(cache_dir))
        self.options = CohortOptions(lam=lam, target_tets=target_tets, label=label,
                                     voxel_size=voxel_size, h=h,
                                     solver_options=dict(solver_options or {}),
                                     preview=preview, threshold=threshold)
        self.device = device
        self.load_kw = {"coords": coords, "shape": shape, "coords_shape": coords_shape,
                        "image": image}

    def key(self, seg, image=None):
        """The cache key of a subject (hex)."""
        from .cohort_cache import subject_hashes
        from .subjects import Subject
        h = subject_hashes(Subject("x", os.fspath(seg), os.fspath(image) if image else None))
        return hashlib.sha256(f"{h['input']};{self.options.result_hash()}".encode()
                              ).hexdigest()[:32], h

    def result_dir(self, seg, image=None):
        """Where the cached result of a subject lives (flattened or not yet)."""
        return os.path.join(self.cache_dir, self.key(seg, image)[0])

    def __call__(self, seg, image=None, id=None):
        if isinstance(seg, dict):
            seg, image, id = seg["seg"], seg.get("image"), seg.get("id", id)
        seg = os.fspath(seg)
        image = os.fspath(image) if image else None
        if id is None:
            base = os.path.basename(seg)
            for suf in ("_seg.nii.gz", "_seg.nii", ".nii.gz", ".nii"):
                if base.endswith(suf):
                    base = base[: -len(suf)]
                    break
            id = base if base not in ("seg", "") else os.path.basename(os.path.dirname(seg))
        key, hashes = self.key(seg, image)
        out = os.path.join(self.cache_dir, key)
        if not self._done(out, hashes):
            self._flatten(seg, image, out, hashes)
        return load_sample(out, id, **self.load_kw)

    def _done(self, out, hashes):
        from .cohort_cache import subject_status
        return subject_status(out, hashes, self.options)[0]

    def _flatten(self, seg, image, out, hashes):
        from .flatten import flatten_batch
        from .cohort_cache import PrepareTask, cohort_record, mesh_cache_path, prepare_task
        from .outputs import OutputDirError
        from .pipeline import finish_subject

        os.makedirs(self.cache_dir, exist_ok=True)
        opts = self.options
        r = prepare_task(PrepareTask("x", seg, image, opts,
                                     cache=mesh_cache_path(self.cache_dir, hashes, opts)))
        if not r.ok:
            raise ValueError(r.error)
        p = r.prepared
        res = flatten_batch([p.solver_input()], lam=opts.lam, device=self.device,
                            **opts.solver_options)[0]
        extra = {"cohort": cohort_record(hashes, opts)}
        try:
            finish_subject(p, res, out, device=self.device, voxel_size=opts.voxel_size,
                           force=os.path.isdir(out) and not self._done(out, hashes),
                           preview=opts.preview, extra_metrics=extra)
        except OutputDirError:
            if not self._done(out, hashes):     # someone else finished it meanwhile: fine
                raise
