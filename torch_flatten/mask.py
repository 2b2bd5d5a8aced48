"""Segmentation to clean mask: the label choice (or probability-map threshold), the
clean-up (largest piece, holes filled, smoothed field), the field-of-view cut, and the
half height ``h`` from the distance transform.

The mask's surface is taken by :mod:`torch_flatten.surface` (for fTetWild) or meshed
directly by :mod:`torch_flatten.meshing`.  A mask that cannot be flattened (empty, too
small, two similar pieces, cut too much by the field of view) raises :class:`InputError`
naming the segmentation.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import scipy.ndimage as ndi

from .errors import InputError
from .nifti import Volume

__all__ = ["select_label", "preprocess_mask", "PreparedMask", "fov_cut",
           "half_height_from_mask", "MAX_CUT_SHARE", "SIMILAR_PIECES_RATIO",
           "MIN_MASK_VOXELS", "MIN_MASK_DEPTH_VOX"]

# Component size ratio (second largest / largest) above which the input is refused:
# two pieces of similar size cannot be told apart (twins, a split segmentation).
SIMILAR_PIECES_RATIO = 0.5
# The smallest mask that is meshed: voxels, and EDT depth (voxels) of its thickest point.
MIN_MASK_VOXELS = 64
MIN_MASK_DEPTH_VOX = 1.5
# Largest share of the placenta's surface that the field of view may cut off.  A disc
# four times as wide as it is thick, cut through its centre, loses 13 %; at 30 % only an
# edge strip narrower than the placenta is thick is left, which cannot be flattened
# meaningfully.
MAX_CUT_SHARE = 0.3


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


def half_height_from_mask(mask: np.ndarray, zooms, percentile: float = 95.0) -> float:
    """Half thickness ``h`` (mm): ``percentile`` of the Euclidean distance transform
    inside the mask, with the voxel sizes as sampling (the paper's estimate)."""
    mask = np.pad(np.asarray(mask, bool), 1)
    edt = ndi.distance_transform_edt(mask, sampling=np.asarray(zooms, np.float64))
    return float(np.percentile(edt[mask], percentile))
