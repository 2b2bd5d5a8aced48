"""Ground-truth comparisons of a flattening against a phantom's known flat map.

Used by ``scripts/evaluate.py`` and ``scripts/evaluate_families.py``: the best 2D
similarity between recovered and true in-plane coordinates (reflections allowed: the
template's in-plane orientation is arbitrary), the in-plane error after it, the
side-label accuracy on the boundary (of given labels, or of a mesh against a phantom's
truth), the texture correlation of ``flat_image`` with the phantom's noise-free texture,
two small mesh helpers (the final template term, normalised tet volumes), and the
per-subject comparison of two family runs in different precisions
(:func:`compare_precisions`).
"""
from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass

import numpy as np

__all__ = ["similarity_2d", "inplane_error", "side_label_accuracy", "template_term",
           "volume_weights", "texture_correlation", "boundary_side_accuracy",
           "PrecisionPair", "compare_precisions", "format_comparison"]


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


def boundary_side_accuracy(phantom, raster, rest, tets, labels):
    """(accuracy, n scored) of a mesh's side labels against the phantom's true sides.

    Scored: boundary vertices that the labels and :meth:`Phantom.boundary_truth` both
    call fetal (1) or maternal (2); artefacts and field-of-view cut faces are left out.

    Parameters
    ----------
    phantom : the :class:`~torch_flatten.phantoms.Phantom`; raster : its
        :meth:`~torch_flatten.phantoms.Phantom.rasterize` output the mesh was made from.
    rest : (N, 3) world mm; tets : (K, 4); labels : (N,) 0 interior, 1 fetal,
        2 maternal, 3 rim (a :class:`~torch_flatten.FlattenResult`'s ``rest_verts``,
        ``tets``, ``labels``).
    """
    from .mesh import boundary_faces
    bv = np.unique(boundary_faces(np.asarray(tets)))
    truth = phantom.boundary_truth(np.asarray(rest)[bv], raster)
    lab = np.asarray(labels)[bv]
    sel = np.isin(lab, (1, 2)) & np.isin(truth, (1, 2))
    return (float((lab[sel] == truth[sel]).mean()) if sel.any() else float("nan"),
            int(sel.sum()))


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


@dataclass
class PrecisionPair:
    """One subject solved by two runs of ``scripts/evaluate_families.py`` (``a``: the
    reference, usually float64; ``b``: usually float32).

    ``iterations``, ``converged``, ``grad_norm``, ``energy``, ``flipped_tets``,
    ``side_accuracy``, ``status`` are ``(a, b)`` pairs (None where a run failed).
    ``ok`` is the float32 target: both converged, ``b`` within twice ``a``'s iterations,
    no flipped tet in either, and the same QC status.
    """

    family: str
    seed: int
    dtypes: tuple
    iterations: tuple
    converged: tuple
    grad_norm: tuple
    energy: tuple
    flipped_tets: tuple
    side_accuracy: tuple
    status: tuple

    @property
    def energy_rel_diff(self) -> float:
        """|E_b - E_a| / |E_a| (nan when either is missing)."""
        a, b = self.energy
        if a is None or b is None:
            return float("nan")
        return abs(b - a) / max(abs(a), 1e-300)

    @property
    def ok(self) -> bool:
        ia, ib = self.iterations
        return (ia is not None and ib is not None and all(self.converged)
                and ib <= 2 * ia and self.flipped_tets == (0, 0)
                and self.status[0] == self.status[1])


def compare_precisions(rows_a, rows_b) -> list:
    """Pair the rows of two ``families.json`` lists by (family, seed).

    Parameters
    ----------
    rows_a, rows_b : lists of the per-subject dicts ``scripts/evaluate_families.py``
        writes (a failed subject has only ``family``, ``seed``, ``status``).

    Returns
    -------
    list of :class:`PrecisionPair`, in ``rows_a``'s order; subjects missing from either
    list are left out.
    """
    by_key = {(r["family"], r["seed"]): r for r in rows_b}
    out = []
    for ra in rows_a:
        rb = by_key.get((ra["family"], ra["seed"]))
        if rb is None:
            continue

        def pair(key):
            return (ra.get(key), rb.get(key))
        out.append(PrecisionPair(
            family=ra["family"], seed=int(ra["seed"]),
            dtypes=(ra.get("dtype", "float64"), rb.get("dtype", "float64")),
            iterations=pair("iterations"), converged=pair("converged"),
            grad_norm=pair("grad_norm"), energy=pair("energy"),
            flipped_tets=pair("flipped_tets"), side_accuracy=pair("side_accuracy"),
            status=pair("status")))
    return out


def format_comparison(pairs) -> str:
    """A markdown table of :func:`compare_precisions` pairs, one row per subject."""
    if not pairs:
        return "(no subject in both runs)"
    da, db = pairs[0].dtypes

    def num(v, fmt):
        return "–" if v is None or (isinstance(v, float) and math.isnan(v)) else format(v, fmt)
    lines = [f"| family | seed | iterations {da} / {db} | converged | final \\|g\\| {da} / {db} "
             f"| energy rel. diff. | flipped | side accuracy {da} / {db} | status | ok |",
             "|" + "---|" * 10]
    for p in pairs:
        lines.append(
            f"| {p.family} | {p.seed} | {num(p.iterations[0], 'd')} / {num(p.iterations[1], 'd')}"
            f" | {'/'.join('yes' if c else 'no' for c in p.converged)}"
            f" | {num(p.grad_norm[0], '.2e')} / {num(p.grad_norm[1], '.2e')}"
            f" | {num(p.energy_rel_diff, '.1e')}"
            f" | {num(p.flipped_tets[0], 'd')} / {num(p.flipped_tets[1], 'd')}"
            f" | {num(p.side_accuracy[0], '.3f')} / {num(p.side_accuracy[1], '.3f')}"
            f" | {p.status[0]} / {p.status[1]} | {'yes' if p.ok else '**no**'} |")
    n_ok = sum(p.ok for p in pairs)
    lines.append(f"\n{n_ok} of {len(pairs)} subjects meet the {db} target (converged, "
                 f"iterations within 2x {da}, no flipped tet, same QC status).")
    return "\n".join(lines)
