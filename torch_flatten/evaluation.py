"""Ground-truth comparisons of a flattening against a phantom's known flat map.

Used by ``scripts/evaluate.py``: the best 2D similarity between recovered and true
in-plane coordinates (reflections allowed: the template's in-plane orientation is
arbitrary), the in-plane error after it, the side-label accuracy on the boundary, the
texture correlation of ``flat_image`` with the phantom's noise-free texture, and two
small mesh helpers (the final template term, normalised tet volumes).
"""
from __future__ import annotations

import json
import os

import numpy as np

__all__ = ["similarity_2d", "inplane_error", "side_label_accuracy", "template_term",
           "volume_weights", "texture_correlation"]


def similarity_2d(src, dst, reflection=True):
    """Best 2D similarity ``dst ~ s R src + t`` (Umeyama), reflections allowed.

    Parameters
    ----------
    src, dst : (P, 2) corresponding points.

    Returns
    -------
    (s, R (2, 2), t (2,), aligned (P, 2)).
    """
    src = np.asarray(src, float); dst = np.asarray(dst, float)
    ms, md = src.mean(0), dst.mean(0)
    xs, xd = src - ms, dst - md
    cov = xd.T @ xs / len(src)
    u, sv, vt = np.linalg.svd(cov)
    d = np.ones(2)
    if not reflection and np.linalg.det(u @ vt) < 0:
        d[-1] = -1
    r = u @ np.diag(d) @ vt
    s = float((sv * d).sum() / max((xs ** 2).sum() / len(src), 1e-300))
    t = md - s * r @ ms
    return s, r, t, src @ (s * r).T + t


def inplane_error(recovered_xy, true_xy, voxel):
    """In-plane error (voxels) after the best 2D similarity: dict median, p95, max,
    scale (recovered -> true), reflected."""
    s, r, t, al = similarity_2d(recovered_xy, true_xy)
    err = np.linalg.norm(al - true_xy, axis=1) / voxel
    return {"median": float(np.median(err)), "p95": float(np.percentile(err, 95)),
            "max": float(err.max()), "scale": s, "reflected": bool(np.linalg.det(r) < 0)}


def side_label_accuracy(pred, true):
    """Fraction of boundary vertices with a correct side, over those that both the method
    and the truth call fetal/maternal (non-rim); also the share of true fetal/maternal
    vertices the method put in its rim."""
    pred = np.asarray(pred); true = np.asarray(true)
    both = np.isin(pred, (1, 2)) & np.isin(true, (1, 2))
    acc = float((pred[both] == true[both]).mean()) if both.any() else float("nan")
    tside = np.isin(true, (1, 2))
    in_rim = float((pred[tside] == 3).mean()) if tside.any() else float("nan")
    return {"accuracy": acc, "n": int(both.sum()), "true_side_in_rim": in_rim}


def template_term(res, voxel):
    """Final template term of the objective, sum_m A_m T(x_m) in voxel^2 units."""
    from torch_flatten.mesh import TetMesh
    m = TetMesh(res.rest_verts, res.tets)
    a = m.normalized_boundary_areas()
    z = res.verts[:, 2] / voxel
    hh = res.h / voxel
    t = np.where(res.labels == 1, (z - hh) ** 2, np.where(res.labels == 2, (z + hh) ** 2, 0.0))
    return float((a * t).sum())


def volume_weights(rest, tets):
    e = rest[tets[:, 1:]] - rest[tets[:, :1]]
    v = np.abs(np.linalg.det(e)) / 6.0
    return v / v.sum()


def texture_correlation(out_dir, ph, rec_coords, true_coords):
    """Pearson correlation of ``flat_image`` with the phantom's noise-free flat texture.

    Template voxels are carried to the truth's flat frame by the 2D similarity fitted on
    the subject's voxels (template xy -> true uv) and by the height fraction ``z / h``."""
    import nibabel as nib
    fi = nib.load(os.path.join(out_dir, "flat_image.nii.gz"))
    img = np.asarray(fi.dataobj, float)
    if img.ndim == 4:
        img = img.mean(-1)
    mask = np.asarray(nib.load(os.path.join(out_dir, "flat_mask.nii.gz")).dataobj) > 0
    s, r, t, _ = similarity_2d(rec_coords[:, :2], true_coords[:, :2])
    ijk = np.argwhere(mask)
    xyz = ijk @ fi.affine[:3, :3].T + fi.affine[:3, 3]
    with open(os.path.join(out_dir, "metrics.json")) as f:
        h = float(json.load(f).get("h_mm", 1.0))
    uv = xyz[:, :2] @ (s * r).T + t
    frac = np.clip(xyz[:, 2] / h, -1, 1)
    w = frac * ph.half_thickness(uv[:, 0], uv[:, 1])
    tex = ph.texture(np.column_stack([uv, w]))
    vals = img[mask]
    if vals.std() == 0 or tex.std() == 0:
        return float("nan"), float("nan")
    # Also away from the flat mask's surface (partial volume with the background there).
    from scipy import ndimage
    inner = ndimage.binary_erosion(mask)[mask]
    c_in = (float(np.corrcoef(vals[inner], tex[inner])[0, 1]) if inner.sum() > 10
            else float("nan"))
    return float(np.corrcoef(vals, tex)[0, 1]), c_in
