"""The side preview: which side of the placenta in the scan was called fetal.

Three orthogonal slices of the original image through the placenta's centre, in voxel
index space, with the mask's outline in each slice coloured by the side label of the
nearest boundary vertex of the rest mesh (fetal red, maternal blue, rim green, the colours
of :func:`torch_flatten.outputs.write_preview`).  One look says whether the fetal colour
lies against the amniotic fluid (the fetal side) or against the uterine wall; a
``stamp`` ("AMBIGUOUS", "SUSPECT") is written across the page when the result needs that
look.
"""
from __future__ import annotations

import numpy as np
from scipy import ndimage
from scipy.spatial import cKDTree

from .outputs import atomic_path
from .template import FETAL, MATERNAL, RIM

__all__ = ["nearest_side", "side_slices", "write_side_preview", "SIDE_COLOURS",
           "FIGSIZE", "DPI"]

# label -> RGB (0-1): fetal red, maternal blue, rim green (matplotlib tab10).
SIDE_COLOURS = {FETAL: (0.839, 0.153, 0.157), MATERNAL: (0.122, 0.467, 0.706),
                RIM: (0.173, 0.627, 0.173)}
_NAMES = {FETAL: "fetal", MATERNAL: "maternal", RIM: "rim"}
# Page size: 15 x 5.6 inches at 80 dpi = 1200 x 448 pixels, three panels side by side.
FIGSIZE = (15.0, 5.6)
DPI = 80
# Panel k (left to right) is the slice across voxel axis k; fixed rectangles (figure
# fractions) so the page layout does not depend on the data.
_PANELS = [(0.05 + 0.33 * k, 0.10, 0.26, 0.70) for k in range(3)]


def nearest_side(ijk, affine, verts, boundary_faces, labels):
    """Side label of the boundary vertex nearest to each voxel.

    Parameters
    ----------
    ijk : (P, 3) voxel indices.
    affine : (4, 4) voxel index -> world mm.
    verts : (N, 3) world mm positions of the rest mesh.
    boundary_faces : (F, 3) its boundary triangles.
    labels : (N,) per-vertex labels (1 fetal, 2 maternal, 3 rim).

    Returns
    -------
    (P,) int8 labels (all 0 when the mesh has no boundary).
    """
    bv = np.unique(np.asarray(boundary_faces))
    if len(ijk) == 0 or len(bv) == 0:
        return np.zeros(len(ijk), np.int8)
    aff = np.asarray(affine, np.float64)
    world = np.asarray(ijk, np.float64) @ aff[:3, :3].T + aff[:3, 3]
    _, nearest = cKDTree(np.asarray(verts, np.float64)[bv]).query(world)
    return np.asarray(labels)[bv][nearest].astype(np.int8)


def side_slices(volume, mask, affine, verts, boundary_faces, labels, centre=None):
    """The three orthogonal slices through ``centre``, with the mask's outline in each
    slice coloured by side (the boundary's intersection with the slice).

    Parameters
    ----------
    volume : (X, Y, Z) float, what is drawn in grey.
    mask : (X, Y, Z) bool.
    affine, verts, boundary_faces, labels : as :func:`nearest_side`.
    centre : (3,) voxel index; default the rounded centroid of ``mask``.

    Returns
    -------
    list of 3 dicts, panel k the slice across voxel axis k: ``axis`` k, ``index`` (the
    slice index), ``axes`` (horizontal, vertical) voxel axes, and ``image``, ``mask``,
    ``overlay`` (labels on the outline, 0 elsewhere): 2D arrays indexed
    ``[vertical, horizontal]``.
    """
    mask = np.asarray(mask, bool)
    if centre is None:
        centre = (np.round(np.argwhere(mask).mean(0)).astype(int) if mask.any()
                  else np.asarray(mask.shape) // 2)
    out = []
    for k in range(3):
        h_ax, v_ax = [a for a in range(3) if a != k]
        idx = int(np.clip(centre[k], 0, mask.shape[k] - 1))
        m2 = np.take(mask, idx, axis=k)
        # Outline: slice pixels of the mask with an 8-neighbour outside it.
        edge = m2 & ~ndimage.binary_erosion(m2, structure=np.ones((3, 3), bool),
                                            border_value=0)
        pix = np.argwhere(edge)                                # (P, 2): (h, v) indices
        ijk = np.insert(pix, k, idx, axis=1)
        lab2 = np.zeros(m2.shape, np.int8)
        lab2[tuple(pix.T)] = nearest_side(ijk, affine, verts, boundary_faces, labels)
        out.append({"axis": k, "index": idx, "axes": (h_ax, v_ax),
                    "image": np.take(volume, idx, axis=k).T, "mask": m2.T,
                    "overlay": lab2.T})
    return out


def _axis_names(affine):
    """'i (axis 0, towards R)' style names of the three voxel axes."""
    import nibabel as nib
    codes = nib.orientations.aff2axcodes(np.asarray(affine, np.float64))
    return [f"{'ijk'[a]} (axis {a}, towards {codes[a]})" for a in range(3)]


def _rgba(overlay):
    """(H, W, 4) colours of an overlay slice, transparent where it is 0."""
    rgba = np.zeros(overlay.shape + (4,))
    for lab, rgb in SIDE_COLOURS.items():
        rgba[overlay == lab] = (*rgb, 1.0)
    return rgba


def write_side_preview(path, image, mask, affine, verts, boundary_faces, labels, *,
                       stamp=None, title="", centre=None):
    """Write the side preview PNG (:data:`FIGSIZE` at :data:`DPI`), atomically.

    Parameters
    ----------
    path : output ``.png``.
    image : (X, Y, Z) or (X, Y, Z, T) array (the first frame is shown), or None: the mask
        is drawn in grey instead.
    mask : (X, Y, Z) the cleaned placenta mask on the same grid.
    affine : (4, 4) voxel index -> world mm of that grid.
    verts : (N, 3) world mm positions of the rest mesh.
    boundary_faces : (F, 3) its boundary triangles.
    labels : (N,) per-vertex labels (1 fetal, 2 maternal, 3 rim).
    stamp : e.g. ``"AMBIGUOUS"`` or ``"SUSPECT"``, written large across the page.
    title : page title.
    centre : (3,) voxel index the slices go through; default the mask's centroid.
    """
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt
    from matplotlib.patches import Patch

    mask = np.asarray(mask) > 0
    if image is None:
        volume, grey = mask.astype(np.float32), (0.0, 2.0)    # mask at mid grey
    else:
        volume = np.asarray(image, np.float32)
        volume = volume[..., 0] if volume.ndim == 4 else volume
        lo, hi = np.percentile(volume, [1, 99])
        grey = (float(lo), float(hi) if hi > lo else float(lo) + 1.0)
    zooms = np.linalg.norm(np.asarray(affine, np.float64)[:3, :3], axis=0)
    names = _axis_names(affine)
    fig = plt.figure(figsize=FIGSIZE, dpi=DPI)
    for rect, sl in zip(_PANELS, side_slices(volume, mask, affine, verts,
                                                  boundary_faces, labels, centre)):
        ax = fig.add_axes(rect)
        h_ax, v_ax = sl["axes"]
        ax.imshow(sl["image"], origin="lower", cmap="gray", vmin=grey[0], vmax=grey[1],
                  interpolation="nearest", aspect=zooms[v_ax] / zooms[h_ax])
        ax.imshow(_rgba(sl["overlay"]), origin="lower", interpolation="nearest",
                  aspect=zooms[v_ax] / zooms[h_ax])
        ax.set_title(f"slice {'ijk'[sl['axis']]} = {sl['index']} (across axis {sl['axis']})",
                     fontsize=10)
        ax.set_xlabel(names[h_ax], fontsize=9)
        ax.set_ylabel(names[v_ax], fontsize=9)
    handles = [Patch(color=SIDE_COLOURS[lab], label=_NAMES[lab]) for lab in (FETAL, MATERNAL, RIM)]
    fig.legend(handles=handles, loc="upper center", bbox_to_anchor=(0.5, 0.94), ncol=3,
               frameon=False, fontsize=10,
               title="outline of the mask: side of the nearest mesh boundary vertex")
    fig.suptitle(title or "fetal / maternal sides in the original image", fontsize=11)
    if stamp:
        fig.text(0.5, 0.5, str(stamp), ha="center", va="center", fontsize=90,
                 fontweight="bold", color=(1.0, 0.6, 0.0), alpha=0.6, rotation=12)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=DPI, format="png")
    plt.close(fig)
