"""Volumes in: load a segmentation and an image (NIfTI, MGH, Analyze, ... through
nibabel), check their geometry, and check that they share one voxel grid.

Every problem with the user's files raises :class:`InputError`, which carries the path
of the file at fault; the command line turns it into ``torch-flatten: error: <file>:
<problem>`` and exit status 2.  Everything geometric downstream is in world millimetres
through the affine (voxel index -> world mm), so anisotropic voxels and oblique or
mirrored (det < 0) orientations need no special case.
"""
from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np

from .errors import InputError

__all__ = ["Volume", "load_nifti", "load_segmentation", "load_image", "check_same_grid",
           "voxel_sizes", "MAX_VOXELS", "VOXEL_SIZE_RANGE"]


@dataclass
class Volume:
    """A loaded NIfTI volume.

    Attributes
    ----------
    data : (X, Y, Z) or (X, Y, Z, T) numpy array (as stored; float for images).
    affine : (4, 4) float64, voxel index -> world mm.
    header : the nibabel header (copied into outputs in the same grid).
    path : the file it came from.
    """

    data: np.ndarray
    affine: np.ndarray
    header: object
    path: str

    @property
    def shape3(self):
        return tuple(self.data.shape[:3])

    @property
    def zooms(self) -> np.ndarray:
        return voxel_sizes(self.affine)

    @property
    def n_frames(self) -> int:
        return 1 if self.data.ndim == 3 else int(self.data.shape[3])


def voxel_sizes(affine) -> np.ndarray:
    """(3,) voxel sizes (mm) along the three voxel axes: column norms of the affine."""
    return np.linalg.norm(np.asarray(affine, dtype=np.float64)[:3, :3], axis=0)


# Formats :func:`load_nifti` names in its messages (it takes any volume nibabel reads).
_FORMATS = "NIfTI-1/2 (.nii, .nii.gz), MGH/MGZ (.mgh, .mgz), Analyze (.hdr/.img), MINC, ..."
# Larger grids are refused before their voxels are read (no MRI volume comes near).
MAX_VOXELS = 2 ** 31
# Voxel sizes (mm) outside this range come from a broken affine, not a scanner.
VOXEL_SIZE_RANGE = (1e-6, 1e6)


def load_nifti(path, what: str = "image") -> Volume:
    """Load a volume image and check its geometry.

    Any format nibabel reads into a spatial image with a voxel -> world affine is taken:
    NIfTI-1/2 (``.nii``, ``.nii.gz``), FreeSurfer MGH/MGZ, Analyze, MINC, ...  Raises
    :class:`InputError` for a missing or unreadable file, a file that is not such an image
    (e.g. GIFTI or CIFTI, or no image at all), fewer than three dimensions (or a singleton
    spatial axis), more than four, more than :data:`MAX_VOXELS` voxels, a singular /
    non-finite affine or voxel sizes outside :data:`VOXEL_SIZE_RANGE`, or voxel data that
    cannot be read (e.g. a truncated file).
    """
    import nibabel as nib
    from nibabel.spatialimages import SpatialImage

    path = os.fspath(path)
    if not os.path.exists(path):
        raise InputError(path, f"{what} file does not exist")
    if os.path.isdir(path):
        raise InputError(path, f"{what} path is a folder, not an image file")
    if not os.access(path, os.R_OK):
        raise InputError(path, f"{what} file is not readable (permissions)")
    try:
        img = nib.load(path)
    except Exception as exc:  # nibabel raises ImageFileError, gzip/EOF errors, ...
        raise InputError(path, f"not a readable NIfTI/MGH/Analyze image file "
                               f"({type(exc).__name__}: {exc}); readable formats: {_FORMATS}") from None
    if not isinstance(img, SpatialImage) or getattr(img, "affine", None) is None:
        raise InputError(path, f"not a volume image: nibabel read it as {type(img).__name__}, "
                               f"which has no voxel grid with an affine; a 3D/4D volume is "
                               f"needed ({_FORMATS})")
    try:
        shape = tuple(int(s) for s in img.shape)
        affine = np.asarray(img.affine, dtype=np.float64)
    except Exception as exc:
        raise InputError(path, f"unusable image header ({type(exc).__name__}: {exc})") from None
    if len(shape) < 3 or min(shape[:3]) < 2:
        raise InputError(path, f"{what} is {len(shape)}D with shape {shape}; a 3D "
                               "volume (or 4D time series) is needed, not a 2D slice")
    if len(shape) > 4 and not all(s == 1 for s in shape[4:]):
        raise InputError(path, f"{what} has {len(shape)} dimensions {shape}; at most "
                               "4 (X, Y, Z, time) are supported")
    if float(np.prod(shape, dtype=np.float64)) > MAX_VOXELS:
        raise InputError(path, f"{what} grid {shape} has more than {MAX_VOXELS} voxels; the "
                               "header is probably corrupt")
    if affine.shape != (4, 4) or not np.isfinite(affine).all():
        raise InputError(path, "the affine (voxel -> world) is singular or not finite")
    zooms = voxel_sizes(affine)
    lo, hi = VOXEL_SIZE_RANGE
    if not (np.all(zooms >= lo) and np.all(zooms <= hi)):
        raise InputError(path, f"the affine (voxel -> world) is singular or its voxel sizes "
                               f"{np.round(zooms, 6).tolist()} mm lie outside [{lo:g}, {hi:g}] mm")
    # Column-normalised, so the test is about the axes' independence, not the scale.
    if abs(np.linalg.det(affine[:3, :3] / zooms)) < 1e-6:
        raise InputError(path, "the affine (voxel -> world) is singular or not finite")
    try:
        data = np.asanyarray(img.dataobj)
    except Exception as exc:
        raise InputError(path, f"could not read the voxel data ({type(exc).__name__}: {exc})") from None
    if data.shape != shape:
        raise InputError(path, f"voxel data has shape {data.shape}, the header says {shape}")
    if data.ndim > 4:
        data = data.reshape(data.shape[:4])
    return Volume(np.asarray(data), affine, img.header, path)


def load_segmentation(path) -> Volume:
    """Load the segmentation (labelmap) volume: 3D, or 4D with a single frame."""
    vol = load_nifti(path, "segmentation")
    if vol.data.ndim == 4:
        if vol.data.shape[3] != 1:
            raise InputError(path, f"segmentation is 4D with {vol.data.shape[3]} frames; a "
                                   "3D labelmap is needed")
        vol.data = vol.data[..., 0]
    dt = vol.data.dtype
    if not (dt == bool or np.issubdtype(dt, np.integer) or np.issubdtype(dt, np.floating)):
        raise InputError(path, f"segmentation voxels have unsupported type {dt} (RGB, complex, "
                               "...); a labelmap of integers is needed")
    if not np.isfinite(vol.data).all():
        raise InputError(path, "segmentation contains NaN/inf values")
    return vol


def check_same_grid(vol: Volume, ref: Volume, atol_mm: float | None = None):
    """Raise :class:`InputError` (naming ``vol.path``) if ``vol`` is not on ``ref``'s grid.

    The grids match when their shapes agree and their corner voxels land within
    ``atol_mm`` in world space (default: 1 % of the smallest voxel size, at least 1e-3 mm,
    which absorbs float32 sform/qform rounding)."""
    if atol_mm is None:
        atol_mm = max(1e-3, 0.01 * float(ref.zooms.min()))
    if vol.shape3 != ref.shape3:
        raise InputError(vol.path, f"image grid {vol.shape3} does not match the segmentation "
                                   f"grid {ref.shape3} ({ref.path})")
    # Compare where the grid's corners land in world space (mm), not raw matrix entries.
    corners = np.array(np.meshgrid(*[[0, s - 1] for s in ref.shape3], indexing="ij")).reshape(3, -1)
    corners = np.vstack([corners, np.ones(corners.shape[1])])
    dev = np.abs(vol.affine @ corners - ref.affine @ corners)[:3].max()
    if dev > atol_mm:
        raise InputError(vol.path, f"image affine does not match the segmentation's ({ref.path}): "
                                   f"voxel positions differ by up to {dev:.3g} mm")


def load_image(path, seg: Volume) -> Volume:
    """Load the image (3D or 4D) and check it lies on the segmentation's grid, finite."""
    vol = load_nifti(path, "image")
    check_same_grid(vol, seg)
    data = vol.data
    if not (data.dtype == bool or np.issubdtype(data.dtype, np.integer)
            or np.issubdtype(data.dtype, np.floating)):
        raise InputError(path, f"image voxels have unsupported type {data.dtype}")
    data = data.astype(np.float32, copy=False)
    bad = ~np.isfinite(data)
    if bad.any():
        raise InputError(path, f"image contains {int(bad.sum())} NaN/inf values")
    vol.data = data
    return vol
