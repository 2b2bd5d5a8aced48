"""Quality of a flattening map: template fit, distortion, injectivity (docs/outputs.md)."""
from __future__ import annotations

import numpy as np

from .mat3 import det3_parts, inv3_parts, matmul3_parts, stack3
from .mesh import tet_corners
from .template import FETAL, MATERNAL

__all__ = ["weighted_stats", "tet_jacobians", "map_metrics", "count_flipped"]

_EDGES = np.array([[0, 1], [0, 2], [0, 3], [1, 2], [1, 3], [2, 3]])


def _weighted_percentile(values, w, q):
    """``values[order][i]`` for ``order = argsort(values)`` and ``i`` the first index where
    the cumulative weight ``cumsum(w[order])`` reaches ``q``: the weighted ``q`` quantile.

    Only the tail on the side of ``q`` is sorted: the values beyond an ``np.partition``
    threshold, taken large enough to hold more than the tail's weight (grown until it
    does).  The same element as a full sort up to the rounding of the cumulative sums.
    """
    n = len(values)
    lower = q <= 0.5
    tail = q if lower else 1.0 - q
    k = min(n - 1, max(1024, int(4 * tail * n)))
    while np.isfinite(values).all() and 4 * k < n:
        if lower:
            idx = np.flatnonzero(values <= np.partition(values, k)[k])
        else:
            idx = np.flatnonzero(values >= np.partition(values, n - 1 - k)[n - 1 - k])
        w_tail = w[idx].sum()
        if w_tail > tail * (1.0 + 1e-9):
            idx = idx[np.argsort(values[idx], kind="stable")]
            base = 0.0 if lower else w.sum() - w_tail     # the weight below the tail
            cdf = base + np.cumsum(w[idx])
            return float(values[idx][min(np.searchsorted(cdf, q), len(idx) - 1)])
        k *= 4
    order = np.argsort(values)
    cdf = np.cumsum(w[order])
    return float(values[order][min(np.searchsorted(cdf, q), n - 1)])


def weighted_stats(values: np.ndarray, weights: np.ndarray) -> dict:
    """Weighted mean, std, 1st/99th percentiles, min and max of ``values``."""
    values = np.asarray(values, dtype=np.float64).ravel()
    weights = np.asarray(weights, dtype=np.float64).ravel()
    w = weights / weights.sum()
    mean = float((w * values).sum())
    std = float(np.sqrt(max((w * (values - mean) ** 2).sum(), 0.0)))
    return {"mean": mean, "std": std, "p1": _weighted_percentile(values, w, 0.01),
            "p99": _weighted_percentile(values, w, 0.99),
            "min": float(values.min()), "max": float(values.max())}


def _jacobian_parts(corners_rest, corners_flat: np.ndarray, rest_edge_inverse=None):
    """(3, 3, K) Jacobians and (K,) rest edge-matrix determinants (6 x the signed rest
    volumes) from (3, 4, K) corners (:func:`~torch_flatten.mesh.tet_corners`); the rest
    corners may be None when ``rest_edge_inverse`` (inverse parts and determinants, as
    :meth:`TetMesh.edge_inverse_parts`) is given."""
    if rest_edge_inverse is None:
        rest_edge_inverse = inv3_parts(corners_rest[:, 1:] - corners_rest[:, :1])
    rinv, rdet = rest_edge_inverse
    return matmul3_parts(corners_flat[:, 1:] - corners_flat[:, :1], rinv), rdet


def tet_jacobians(rest: np.ndarray, flat: np.ndarray, tets: np.ndarray,
                  return_rest_det: bool = False):
    """(K, 3, 3) Jacobians of the piecewise-linear map rest -> flat.

    With ``return_rest_det`` also the (K,) determinants of the rest edge matrices
    (6 x the signed rest volumes), computed on the way.
    """
    j, rdet = _jacobian_parts(tet_corners(rest, tets), tet_corners(flat, tets))
    j = stack3(j)
    return (j, rdet) if return_rest_det else j


def count_flipped(flat: np.ndarray, tets: np.ndarray) -> int:
    """Number of tets with non-positive signed volume."""
    c = tet_corners(np.asarray(flat, np.float64), tets)
    return int((det3_parts(c[:, 1:] - c[:, :1]) <= 0).sum())


def map_metrics(rest, flat, tets, labels, h, voxel_size, *, rest_edge_inverse=None):
    """The metrics of docs/outputs.md for one map (rest and flat in mm).

    ``rest_edge_inverse``: the rest mesh's :meth:`TetMesh.edge_inverse_parts
    <torch_flatten.mesh.TetMesh.edge_inverse_parts>` when at hand (not recomputed).

    Returns
    -------
    metrics : dict (``template_distance_vox``, ``distortion_above_min``, ``log2_detJ``,
        ``log2_edge_ratio``, ``flipped_tets``, ``h_mm``, ``n_verts``, ``n_tets``).
    per_tet : dict of arrays ``distortion`` (K,), ``log2_detJ`` (K,),
        ``log2_edge_ratio`` (K, 6).
    """
    rest = np.asarray(rest, np.float64)
    flat = np.asarray(flat, np.float64)
    cr, cf = tet_corners(rest, tets), tet_corners(flat, tets)     # (3, 4, K)
    j, rdet = _jacobian_parts(cr, cf, rest_edge_inverse)
    with np.errstate(divide="ignore", invalid="ignore"):
        jinv, det = inv3_parts(j)
        flipped = int((det <= 0).sum())
        dist = np.where(det > 0, (j * j).sum((0, 1)) + (jinv * jinv).sum((0, 1)), np.inf)
        log2det = np.log2(det)
    del j, jinv

    def squared_edges(c):                              # (6, K)
        out = np.empty((6, c.shape[2]))
        for e, (i, j) in enumerate(_EDGES):
            d = c[0, j] - c[0, i]
            np.multiply(d, d, out=out[e])
            for x in (1, 2):
                d = c[x, j] - c[x, i]
                out[e] += d * d
        return out

    # log2 of the length ratio: half the log2 of the squared ratio.
    log2edge = np.log2(squared_edges(cf) / squared_edges(cr))
    log2edge *= 0.5
    log2edge = np.ascontiguousarray(log2edge.T)
    vol = np.abs(rdet) / 6.0
    v = vol / vol.sum()
    side = (labels == FETAL) | (labels == MATERNAL)
    target = np.where(labels == FETAL, h, -h)
    tdist = np.abs(flat[side, 2] - target[side]) / voxel_size
    finite = np.isfinite(log2det)
    metrics = {
        "template_distance_vox": ({"median": float(np.median(tdist)),
                                   "p95": float(np.percentile(tdist, 95)),
                                   "max": float(tdist.max())} if len(tdist) else
                                  {"median": float("nan"), "p95": float("nan"), "max": float("nan")}),
        "distortion_above_min": float((v * dist).sum() / 6.0 - 1.0),
        "log2_detJ": weighted_stats(log2det[finite], v[finite]) if finite.any() else {},
        "log2_edge_ratio": weighted_stats(log2edge, np.repeat(v[:, None] / 6.0, 6, 1)),
        "flipped_tets": flipped,
        "h_mm": float(h),
        "n_verts": int(len(rest)),
        "n_tets": int(len(tets)),
    }
    return metrics, {"distortion": dist, "log2_detJ": log2det, "log2_edge_ratio": log2edge}
