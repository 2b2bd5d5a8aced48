"""Quality of a flattening map: template fit, distortion, injectivity (docs/outputs.md)."""
from __future__ import annotations

import numpy as np

from .template import FETAL, MATERNAL

__all__ = ["weighted_stats", "tet_jacobians", "map_metrics", "count_flipped"]

_EDGES = np.array([[0, 1], [0, 2], [0, 3], [1, 2], [1, 3], [2, 3]])


def weighted_stats(values: np.ndarray, weights: np.ndarray) -> dict:
    """Weighted mean, std, 1st/99th percentiles, min and max of ``values``."""
    values = np.asarray(values, dtype=np.float64).ravel()
    weights = np.asarray(weights, dtype=np.float64).ravel()
    w = weights / weights.sum()
    mean = float((w * values).sum())
    std = float(np.sqrt(max((w * (values - mean) ** 2).sum(), 0.0)))
    order = np.argsort(values)
    cdf = np.cumsum(w[order])

    def pct(q):
        return float(values[order][min(np.searchsorted(cdf, q), len(values) - 1)])

    return {"mean": mean, "std": std, "p1": pct(0.01), "p99": pct(0.99),
            "min": float(values.min()), "max": float(values.max())}


def tet_jacobians(rest: np.ndarray, flat: np.ndarray, tets: np.ndarray) -> np.ndarray:
    """(K, 3, 3) Jacobians of the piecewise-linear map rest -> flat."""
    er = (rest[tets[:, 1:]] - rest[tets[:, :1]]).transpose(0, 2, 1)
    ef = (flat[tets[:, 1:]] - flat[tets[:, :1]]).transpose(0, 2, 1)
    return ef @ np.linalg.inv(er)


def count_flipped(flat: np.ndarray, tets: np.ndarray) -> int:
    """Number of tets with non-positive signed volume."""
    e = flat[tets[:, 1:]] - flat[tets[:, :1]]
    return int((np.linalg.det(e) <= 0).sum())


def map_metrics(rest, flat, tets, labels, h, voxel_size):
    """The metrics of docs/outputs.md for one map (rest and flat in mm).

    Returns
    -------
    metrics : dict (``template_distance_vox``, ``distortion_above_min``, ``log2_detJ``,
        ``log2_edge_ratio``, ``flipped_tets``, ``h_mm``, ``n_verts``, ``n_tets``).
    per_tet : dict of arrays ``distortion`` (K,), ``log2_detJ`` (K,),
        ``log2_edge_ratio`` (K, 6).
    """
    rest = np.asarray(rest, np.float64)
    flat = np.asarray(flat, np.float64)
    j = tet_jacobians(rest, flat, tets)
    det = np.linalg.det(j)
    flipped = int((det <= 0).sum())
    with np.errstate(divide="ignore", invalid="ignore"):
        jinv = np.linalg.inv(j)
        dist = np.where(det > 0, (j ** 2).sum((1, 2)) + (jinv ** 2).sum((1, 2)), np.inf)
        log2det = np.log2(det)
    e_r = np.linalg.norm(rest[tets[:, _EDGES[:, 1]]] - rest[tets[:, _EDGES[:, 0]]], axis=2)
    e_f = np.linalg.norm(flat[tets[:, _EDGES[:, 1]]] - flat[tets[:, _EDGES[:, 0]]], axis=2)
    log2edge = np.log2(e_f / e_r)
    er = rest[tets[:, 1:]] - rest[tets[:, :1]]
    vol = np.abs(np.linalg.det(er)) / 6.0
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
