"""NIfTI in, clean mask out: loading, validation, label choice, mask clean-up and the
field-of-view cut, the marching-cubes surface (for fTetWild), h from the distance transform.
Meshing itself is in :mod:`torch_flatten.meshing`, mesh files in :mod:`torch_flatten.mesh_io`.

Everything geometric is in world millimetres through the NIfTI affine (voxel index ->
world mm), so anisotropic voxels and oblique or mirrored (det < 0) orientations need no
special case downstream.  Barycentric coordinates are invariant under affine maps, which
is why :mod:`torch_flatten.resample` can locate points in voxel index space.

Every problem with the user's files raises :class:`InputError`, which carries the path
of the file at fault; the command line turns it into ``torch-flatten: error: <file>:
<problem>`` and exit status 2.
"""
from __future__ import annotations

import os
from dataclasses import dataclass, field

import numpy as np
import scipy.ndimage as ndi

from .errors import InputError

__all__ = ["InputError", "Volume", "load_nifti", "load_segmentation", "load_image",
           "select_label", "preprocess_mask", "PreparedMask", "fov_cut", "MAX_CUT_SHARE", "extract_surface",
           "clean_surface",
           "half_height_from_mask", "voxel_sizes", "check_same_grid"]

# Component size ratio (second largest / largest) above which the input is refused:
# two pieces of similar size cannot be told apart (twins, a split segmentation).
SIMILAR_PIECES_RATIO = 0.5
# The smallest mask that is meshed: voxels, and EDT depth (voxels) of its thickest point.
MIN_MASK_VOXELS = 64
MIN_MASK_DEPTH_VOX = 1.5
MIN_TETS = 50
# Largest share of the placenta's surface that the field of view may cut off.  A disc
# four times as wide as it is thick, cut through its centre, loses 13 %; at 30 % only an
# edge strip narrower than the placenta is thick is left, which cannot be flattened
# meaningfully.
MAX_CUT_SHARE = 0.3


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


def select_label(seg: Volume, label=None, *, threshold=None, notes=None) -> np.ndarray:
    """Boolean mask of the placenta.

    Parameters
    ----------
    seg : the segmentation.
    label : take ``seg == label``; by default every non-zero voxel (all labels merged).
    threshold : take ``seg >= threshold`` (a finite number > 0): for a probability map.
        A labelmap whose values are not all integers is refused without it (it looks like
        a probability map, and "non-zero" would take every voxel the network touched).
        ``label`` and ``threshold`` select in different ways and are not combined: giving
        both is an :class:`~torch_flatten.errors.ArgumentError`.
    notes : a list; when ``label`` is None and several non-zero labels are merged, a
        message naming them is appended (e.g. ``"merged labels [1, 2, 3] (no --label
        given)"``).

    Raises
    ------
    InputError : non-integer values without ``threshold``, or an empty mask.
    ArgumentError : a bad ``threshold``, or ``label`` and ``threshold`` together.
    """
    from .errors import ArgumentError

    data = seg.data
    if threshold is not None:
        if label is not None:
            raise ArgumentError("threshold", "give either a label (--label: one label of an "
                                             "integer labelmap) or a threshold (--threshold: "
                                             "binarise a probability map), not both")
        if isinstance(threshold, bool):
            raise ArgumentError("threshold", f"must be a finite number > 0, got {threshold!r}")
        try:
            t = float(threshold)
        except (TypeError, ValueError):
            raise ArgumentError("threshold", f"must be a finite number > 0, got {threshold!r}") from None
        if not (np.isfinite(t) and t > 0):
            raise ArgumentError("threshold", f"must be a finite number > 0 (voxels >= T are "
                                             f"placenta), got {threshold!r}")
        mask = data >= t
        what = f"voxels >= {t:g} (threshold; values range [{_fmt(data.min())}, {_fmt(data.max())}])"
    else:
        if np.issubdtype(data.dtype, np.floating):
            frac = data != np.round(data)
            if frac.any():
                example = float(data[frac].flat[0])
                raise InputError(seg.path, f"segmentation values are not all integers (e.g. "
                                           f"{example:.4g}, range [{_fmt(data.min())}, "
                                           f"{_fmt(data.max())}]): it looks like a probability "
                                           "map; pass --threshold T (voxels >= T are placenta)")
        if label is None:
            mask = data != 0
            what = "non-zero voxels"
            present = np.unique(data[mask]) if mask.any() else np.zeros(0)
            if len(present) > 1 and notes is not None:
                shown = [_label_value(x) for x in present[:10]]
                more = f" and {len(present) - 10} more" if len(present) > 10 else ""
                notes.append(f"merged labels {shown}{more} (no --label given)")
        else:
            mask = data == label
            what = f"voxels with label {label}"
    if not mask.any():
        present = np.unique(data[data != 0])[:10].tolist() if data.size else []
        hint = f" (labels present: {present})" if label is not None and present else ""
        raise InputError(seg.path, f"empty mask: the segmentation has no {what}{hint}")
    return mask


def _fmt(x) -> str:
    return f"{float(x):.4g}"


def _label_value(x):
    """A label as a plain int when it is one (labels of float maps print as 1, not 1.0)."""
    return int(x) if float(x).is_integer() else float(x)


@dataclass
class PreparedMask:
    """The cleaned mask and the smooth field its surface is taken from.

    Attributes
    ----------
    mask : (X, Y, Z) bool, largest 26-connected component with holes filled.
    field : (X, Y, Z) float32, the smoothed mask; its 0.5 level set is the surface.
    n_components : number of 26-connected pieces in the raw mask.
    dropped_voxels : voxels of the pieces that were dropped.
    warnings : list of str (pieces dropped, ...).
    cut : the field-of-view cut (:func:`fov_cut`): ``voxels``, ``area_mm2``, ``share``.
    """

    mask: np.ndarray
    field: np.ndarray
    n_components: int
    dropped_voxels: int
    warnings: list = field(default_factory=list)
    cut: dict = field(default_factory=dict)


def fov_cut(mask: np.ndarray, zooms) -> dict:
    """How much of the mask's surface the volume border cuts off.

    Parameters
    ----------
    mask : (X, Y, Z) bool.
    zooms : (3,) voxel sizes (mm).

    Returns
    -------
    dict with ``voxels`` (mask voxels on the outermost slices), ``area_mm2`` (their voxel
    faces on the border) and ``share`` (that area over the whole voxel-face surface of the
    mask, the border counted as outside).
    """
    mask = np.asarray(mask, bool)
    zooms = np.asarray(zooms, np.float64)
    face = np.array([zooms[1] * zooms[2], zooms[0] * zooms[2], zooms[0] * zooms[1]])
    cut_area = total = 0.0
    border = np.zeros_like(mask)
    for a in range(3):
        lo, hi = np.take(mask, 0, axis=a), np.take(mask, -1, axis=a)
        cut_area += face[a] * (lo.sum() + hi.sum())
        total += face[a] * np.count_nonzero(np.diff(np.pad(mask, [(1, 1) if b == a else (0, 0)
                                                                   for b in range(3)]).astype(np.int8),
                                                    axis=a))
        idx = [slice(None)] * 3
        idx[a] = [0, -1]
        border[tuple(idx)] = True
    return {"voxels": int((mask & border).sum()), "area_mm2": float(cut_area),
            "share": float(cut_area / total) if total > 0 else 0.0}


def preprocess_mask(mask: np.ndarray, zooms, path="segmentation", *, sigma_mm=None) -> PreparedMask:
    """Clean the placenta mask (Sec. 3 of the paper, as the authors' code does).

    Largest 26-connected component (refused when the second largest has more than
    ``SIMILAR_PIECES_RATIO`` of its voxels; else the rest is dropped with a warning),
    holes filled, then a Gaussian blur of ``sigma_mm`` (default: the smallest voxel size,
    i.e. about one voxel, anisotropic voxels get the same blur in mm) whose 0.5 level set
    is the surface.

    We do not dilate first (the authors dilate 1 voxel, then blur with sigma 1.5 and take
    the 0.5 level, which moves the surface outwards by about a voxel): a symmetric blur
    thresholded at 0.5 keeps the surface where the mask boundary is (halfway between
    inside and outside voxel centres) on flat parts and only rounds edges and corners.

    A placenta cut by the field of view (touching the volume border) is kept, with a
    warning and the cut in ``PreparedMask.cut``: outside the volume counts as outside the
    placenta, so its surface closes along the border, and the cut faces become rim.

    Raises :class:`InputError` for similar-sized pieces, a cut off more than
    ``MAX_CUT_SHARE`` of the surface, or a mask too small / thin to mesh.
    """
    zooms = np.asarray(zooms, dtype=np.float64)
    mask = np.asarray(mask, bool)
    notes = []
    lab, n = ndi.label(mask, structure=np.ones((3, 3, 3), bool))
    sizes = np.bincount(lab.ravel())[1:]
    order = np.argsort(-sizes, kind="stable")
    keep = order[0] + 1
    dropped = int(sizes.sum() - sizes[order[0]])
    if n > 1:
        second = sizes[order[1]]
        msg = (f"mask has {n} separate pieces (26-connected) of {sorted(sizes.tolist(), reverse=True)[:5]} "
               "voxels")
        if second > SIMILAR_PIECES_RATIO * sizes[order[0]]:
            raise InputError(path, msg + f"; the two largest are of similar size ({sizes[order[0]]} "
                                   f"and {second}), so it is unclear which is the placenta: "
                                   "select one with --label or fix the segmentation")
        notes.append(msg + f"; kept the largest ({sizes[order[0]]} voxels), dropped {dropped}")
    mask = lab == keep
    cut = fov_cut(mask, zooms)
    if cut["voxels"]:
        if cut["share"] > MAX_CUT_SHARE:
            raise InputError(path, f"the placenta is cut off by the field of view: "
                                   f"{cut['area_mm2']:.0f} mm^2 of its surface "
                                   f"({100 * cut['share']:.0f} %) lies on the volume border "
                                   f"(more than {100 * MAX_CUT_SHARE:.0f} %), too little is "
                                   "left to flatten")
        notes.append(f"the placenta is cut by the field of view: {cut['voxels']} voxels on "
                     f"the outermost slices, {cut['area_mm2']:.0f} mm^2 "
                     f"({100 * cut['share']:.1f} % of its surface); the cut faces are "
                     "treated as rim")
    mask = ndi.binary_fill_holes(mask)
    nvox = int(mask.sum())
    depth = ndi.distance_transform_edt(np.pad(mask, 1)).max()
    if nvox < MIN_MASK_VOXELS or depth < MIN_MASK_DEPTH_VOX:
        raise InputError(path, f"mask too small to mesh ({nvox} voxels, at most {depth:.1f} "
                               f"voxels deep; need >= {MIN_MASK_VOXELS} voxels and >= "
                               f"{MIN_MASK_DEPTH_VOX} deep)")
    sigma_mm = float(zooms.min()) if sigma_mm is None else float(sigma_mm)
    sigma = sigma_mm / zooms if sigma_mm > 0 else np.zeros(3)
    # Pad so the blur and marching cubes see background all round.
    field_ = ndi.gaussian_filter(mask.astype(np.float32), sigma=sigma, mode="constant")
    if field_.max() <= 0.5:
        raise InputError(path, f"mask too small to mesh: it vanishes after smoothing "
                               f"(sigma {sigma_mm:.2g} mm); {nvox} voxels")
    return PreparedMask(mask, field_.astype(np.float32), int(n), dropped, notes, cut)


def extract_surface(field_: np.ndarray, affine, level: float = 0.5):
    """Closed surface of ``field_ >= level`` in world mm, wound with outward normals.

    Marching cubes runs on the zero-padded field in voxel index space; the vertices are
    then mapped through the affine.  The winding is fixed from the sign of the enclosed
    volume after the mapping, so it is outward whether or not the affine flips
    handedness (det < 0).

    Returns
    -------
    verts : (V, 3) float64 world mm.
    faces : (F, 3) int64, outward.
    """
    from skimage.measure import marching_cubes

    pad = 1
    f = np.pad(np.asarray(field_, np.float32), pad)
    verts, faces, _, _ = marching_cubes(f, level=level, allow_degenerate=False)
    verts = verts.astype(np.float64) - pad
    affine = np.asarray(affine, np.float64)
    world = verts @ affine[:3, :3].T + affine[:3, 3]
    faces = faces.astype(np.int64)
    if _signed_volume(world, faces) < 0:
        faces = faces[:, ::-1].copy()
    return world, faces


def _signed_volume(verts, faces):
    v = verts[faces]
    return float(np.einsum("ij,ij->i", v[:, 0], np.cross(v[:, 1], v[:, 2])).sum() / 6.0)


def clean_surface(verts, faces, path="segmentation", max_faces=None):
    """Merge duplicate vertices, drop degenerate faces, keep the largest closed piece.

    Optionally decimates to ``max_faces`` (needs trimesh's quadric decimation backend,
    skipped with no error when it is not installed: fTetWild simplifies within its
    envelope anyway).  Returns ``(verts, faces)`` outward wound.
    """
    import trimesh

    m = trimesh.Trimesh(verts, faces, process=True, validate=False)
    m.update_faces(m.nondegenerate_faces())
    m.remove_unreferenced_vertices()
    parts = m.split(only_watertight=False)
    if len(parts) > 1:
        m = max(parts, key=lambda p: abs(p.volume) if p.is_watertight else p.area)
    if max_faces is not None and len(m.faces) > max_faces:
        try:
            m = m.simplify_quadric_decimation(face_count=int(max_faces))
        except Exception:  # backend (fast_simplification) missing
            pass
    v = np.asarray(m.vertices, np.float64)
    f = np.asarray(m.faces, np.int64)
    if len(f) < 4:
        raise InputError(path, "mask too small to mesh: its surface has fewer than 4 triangles")
    if _signed_volume(v, f) < 0:
        f = f[:, ::-1].copy()
    return v, f


def half_height_from_mask(mask: np.ndarray, zooms, percentile: float = 95.0) -> float:
    """Half thickness ``h`` (mm): ``percentile`` of the Euclidean distance transform
    inside the mask, with the voxel sizes as sampling (the paper's estimate)."""
    mask = np.pad(np.asarray(mask, bool), 1)
    edt = ndi.distance_transform_edt(mask, sampling=np.asarray(zooms, np.float64))
    return float(np.percentile(edt[mask], percentile))
