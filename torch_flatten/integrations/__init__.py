"""Adapters for existing data pipelines: :mod:`torch_flatten.integrations.monai` (a MONAI
dictionary transform) and :mod:`torch_flatten.integrations.torchio` (a TorchIO
transform).

Both wrap :class:`torch_flatten.data.FlattenTransform`, so they share its on-disk cache.
Importing this package imports neither library; each submodule imports its own on first
use and, when it is missing, raises an ImportError naming the extra to install
(``pip install "torch_flatten[monai]"`` / ``"torch_flatten[torchio]"``).

In-memory volumes (a MONAI ``MetaTensor``, a loaded TorchIO image, an array with an
affine) are written once to ``<cache_dir>/.inputs/<sha256>_{seg,image}.nii.gz``, named by
the hash of their voxels and affine, and flattened from there: the same volume given
again, from either library, finds the same cached result.
"""
from __future__ import annotations

import hashlib
import importlib
import os
import tempfile

import numpy as np

__all__ = ["require", "stage_volume", "subject_id"]

#: Decimals of the affine that count for the content hash: the same file read by
#: nibabel (MONAI) and SimpleITK (TorchIO) gives affines that differ in the last bits.
_AFFINE_DECIMALS = 6


def require(module, extra):
    """Import ``module`` or raise an ImportError that names the extra to install."""
    try:
        return importlib.import_module(module)
    except ImportError as exc:
        raise ImportError(
            f"torch_flatten.integrations.{extra} needs {module}, which is not installed "
            f"({exc}); install it with: pip install \"torch_flatten[{extra}]\" (from a "
            f"checkout: pip install --no-build-isolation -e \".[{extra}]\")") from exc


def subject_id(path):
    """A subject id from a segmentation file name, as :class:`FlattenTransform` derives
    it: ``sub01_seg.nii.gz`` -> ``sub01``, ``sub01/seg.nii.gz`` -> ``sub01``."""
    path = os.fspath(path)
    base = os.path.basename(path)
    for suf in ("_seg.nii.gz", "_seg.nii", ".nii.gz", ".nii"):
        if base.endswith(suf):
            base = base[: -len(suf)]
            break
    return base if base not in ("seg", "") else os.path.basename(os.path.dirname(path))


def _canonical(data, kind):
    """The voxels as they are written and hashed: a segmentation with integer values as
    the smallest fitting integer type (MONAI loads one as float32, TorchIO as its stored
    type; either gives the same file), an image as float32."""
    data = np.asarray(data)
    if data.dtype == bool:
        return data.astype(np.uint8)
    if kind == "seg":
        if np.issubdtype(data.dtype, np.floating):
            if not np.all(np.isfinite(data)) or np.any(data != np.round(data)):
                return data.astype(np.float32)     # a probability map: keep its values
        lo, hi = (float(data.min()), float(data.max())) if data.size else (0.0, 0.0)
        for t in (np.uint8, np.int16, np.int32):
            if np.iinfo(t).min <= lo and hi <= np.iinfo(t).max:
                return data.astype(t)
        return data.astype(np.float32)
    return data.astype(np.float32)


def stage_volume(cache_dir, data, affine, kind):
    """Write a (X, Y, Z) or (X, Y, Z, T) volume with its voxel-to-mm ``affine`` to
    ``<cache_dir>/.inputs/`` (once; named by its content) and return the path.

    Parameters
    ----------
    cache_dir : the transform's cache folder.
    data : array-like, the voxels, spatial axes first.
    affine : (4, 4) voxel index -> world mm (RAS, as in NIfTI).
    kind : ``"seg"`` or ``"image"``.
    """
    import nibabel as nib

    data = np.ascontiguousarray(_canonical(data, kind))
    affine = np.asarray(affine, np.float64)
    if affine.shape != (4, 4) or not np.all(np.isfinite(affine)):
        raise ValueError(f"{kind}: the affine must be a finite 4 x 4 matrix, got "
                         f"{affine.shape}")
    if data.ndim not in (3, 4):
        raise ValueError(f"{kind}: expected a 3D or 4D volume, got shape {data.shape}")
    h = hashlib.sha256()
    h.update(f"{kind};{data.dtype.str};{data.shape};".encode())
    h.update(np.round(affine, _AFFINE_DECIMALS).tobytes())
    h.update(memoryview(data).cast("B"))
    folder = os.path.join(os.path.abspath(os.fspath(cache_dir)), ".inputs")
    path = os.path.join(folder, f"{h.hexdigest()[:32]}_{kind}.nii.gz")
    if os.path.isfile(path):
        return path
    os.makedirs(folder, exist_ok=True)
    img = nib.Nifti1Image(data, affine)
    img.header.set_xyzt_units("mm", "sec")
    img.header.set_qform(affine, code=1)
    img.header.set_sform(affine, code=1)
    fd, tmp = tempfile.mkstemp(prefix=f".partial-{kind}-", suffix=".nii.gz", dir=folder)
    os.close(fd)
    try:
        nib.save(img, tmp)
        # A hard link never replaces a file: a concurrent writer of the same volume
        # (DataLoader workers) keeps the first copy, whose hash the cache already holds.
        try:
            os.link(tmp, path)
        except FileExistsError:
            pass
        except OSError:
            os.replace(tmp, path)      # a file system without hard links
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return path
