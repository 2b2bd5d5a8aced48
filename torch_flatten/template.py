"""The two-plane template: its term (pure-torch reference) and the half height ``h``.

``T(x) = (x_z - h)^2`` on the fetal side, ``(x_z + h)^2`` on the maternal side, 0 on the
rim and inside (Eq. 3 of the paper), weighted by the normalised boundary areas ``A_m``.
"""
from __future__ import annotations

import numpy as np
import torch
from scipy.spatial import cKDTree

# Vertex labels of FlattenResult.labels (docs/outputs.md), re-exported.
from .labels import FETAL, INTERIOR, MATERNAL, RIM  # noqa: F401

__all__ = ["FETAL", "MATERNAL", "RIM", "INTERIOR", "template_targets",
           "template_density_reference", "template_density_backward_reference",
           "half_height_from_mesh"]


def template_targets(labels, areas, h):
    """Per-vertex target height and weight of the template term.

    Parameters
    ----------
    labels : (N,) int array (0 interior, 1 fetal, 2 maternal, 3 rim).
    areas : (N,) float array, normalised boundary vertex areas.
    h : float or (N,) array, the half height.

    Returns
    -------
    target : (N,) float, +h fetal, -h maternal, 0 elsewhere.
    weight : (N,) float, ``areas`` on fetal/maternal vertices, 0 elsewhere.
    """
    labels = np.asarray(labels)
    h = np.broadcast_to(np.asarray(h, dtype=np.float64), labels.shape)
    target = np.where(labels == FETAL, h, np.where(labels == MATERNAL, -h, 0.0))
    weight = np.where((labels == FETAL) | (labels == MATERNAL), areas, 0.0)
    return target, weight


def template_density_reference(verts, target, weight):
    """(N,) per-vertex template terms ``weight * (z - target)^2``."""
    return weight * (verts[:, 2] - target) ** 2


def template_density_backward_reference(grad, verts, target, weight):
    """(N, 3) gradient of ``sum grad * weight * (z - target)^2``: only z is non-zero."""
    out = torch.zeros_like(verts)
    out[:, 2] = 2.0 * grad * weight * (verts[:, 2] - target)
    return out


def half_height_from_mesh(verts: np.ndarray, tets: np.ndarray, faces: np.ndarray,
                          percentile: float = 95.0) -> float:
    """Half thickness ``h``: a percentile of the depth of the volume below its surface.

    The mesh analogue of the paper's distance-transform estimate: the distance from tet
    centroids to the boundary (sampled at vertices, edge midpoints and face centroids),
    weighted by tet volume, and its 95th percentile.
    """
    tri = verts[faces]
    samples = np.concatenate([verts[np.unique(faces)], tri.mean(1),
                              0.5 * (tri[:, 0] + tri[:, 1]), 0.5 * (tri[:, 1] + tri[:, 2]),
                              0.5 * (tri[:, 2] + tri[:, 0])])
    cent = verts[tets].mean(1)
    dist, _ = cKDTree(samples).query(cent)
    e = verts[tets[:, 1:]] - verts[tets[:, :1]]
    vol = np.abs(np.linalg.det(e)) / 6.0
    order = np.argsort(dist)
    cdf = np.cumsum(vol[order]) / vol.sum()
    return float(dist[order][min(np.searchsorted(cdf, percentile / 100.0), len(dist) - 1)])
