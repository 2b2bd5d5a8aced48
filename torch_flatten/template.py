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
from .mesh import tet_signed_volumes

__all__ = ["FETAL", "MATERNAL", "RIM", "INTERIOR", "template_targets",
           "template_density_reference", "template_density_backward_reference",
           "half_height_from_mesh", "depth_sample", "DEPTH_SAMPLES"]

# Above this many tets the depth percentile of half_height_from_mesh is taken over a
# volume-proportional sample of this many tets: a nearest-sample query from deep inside
# costs tens of microseconds (the ball around it reaches hundreds of surface samples).
DEPTH_SAMPLES = 50_000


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


def _boundary_samples(verts, faces):
    """(S, 3) boundary points: the vertices, face centroids and edge midpoints of ``faces``,
    each edge once (it borders two faces; its midpoint is the same point from both, since
    ``a + b == b + a`` in floating point)."""
    tri = verts[faces]
    e = faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2)
    lo, hi = e.min(1).astype(np.int64), e.max(1).astype(np.int64)
    key = np.unique(lo * len(verts) + hi)
    a, b = key // len(verts), key % len(verts)
    return np.concatenate([verts[np.unique(faces)], tri.mean(1), 0.5 * (verts[a] + verts[b])])


def _spread10(x):
    """Bits 0..9 of int64 ``x`` moved to bits 0, 3, 6, ..., 27 (a 3D Morton code)."""
    x = (x | (x << 16)) & 0x030000FF
    x = (x | (x << 8)) & 0x0300F00F
    x = (x | (x << 4)) & 0x030C30C3
    return (x | (x << 2)) & 0x09249249


def depth_sample(centroids, volumes, n):
    """(n,) tet indices drawn with probability proportional to volume, spread over space.

    Deterministic systematic sampling: the tets are ordered along a Z-order (Morton) curve
    of their centroids on a 1024^3 grid, that order is cut into ``n`` strata of equal
    volume, and the tet at the middle of each stratum stands for it (a tet larger than a
    stratum is drawn more than once).  Each drawn tet carries weight 1: an unbiased
    estimate of the volume distribution of anything per tet.

    Parameters
    ----------
    centroids : (K, 3); volumes : (K,) positive; n : number of draws.
    """
    lo = centroids.min(0)
    span = max(float((centroids.max(0) - lo).max()), 1e-300)
    g = np.minimum((centroids - lo) * (1024.0 / span), 1023).astype(np.int64)
    key = _spread10(g[:, 0]) | (_spread10(g[:, 1]) << 1) | (_spread10(g[:, 2]) << 2)
    order = np.argsort(key, kind="stable")
    c = np.cumsum(volumes[order])
    levels = (np.arange(n) + 0.5) * (c[-1] / n)
    return order[np.minimum(np.searchsorted(c, levels), len(c) - 1)]


def half_height_from_mesh(verts: np.ndarray, tets: np.ndarray, faces: np.ndarray,
                          percentile: float = 95.0, *, max_samples: int = DEPTH_SAMPLES,
                          volumes=None, centroids=None) -> float:
    """Half thickness ``h``: a percentile of the depth of the volume below its surface.

    The mesh analogue of the paper's distance-transform estimate: the distance from tet
    centroids to the boundary (sampled at vertices, edge midpoints and face centroids),
    weighted by tet volume, and its 95th percentile.  Above ``max_samples`` tets the
    percentile is taken over ``max_samples`` tets drawn by :func:`depth_sample` (about
    2e-4 and 2e-3 relative error on bowl phantoms of 0.29M and 1.18M tets); up to it,
    over every tet, exactly.

    Parameters
    ----------
    verts : (N, 3); tets : (K, 4) positively oriented; faces : (F, 3) boundary faces.
    percentile : in [0, 100].
    max_samples : tets beyond which the depth is sampled.
    volumes, centroids : (K,) tet volumes and (K, 3) centroids, when already known.

    Returns
    -------
    h in the units of ``verts``.
    """
    samples = _boundary_samples(verts, faces)
    if centroids is None:
        centroids = verts[tets].mean(1)
    if volumes is None:
        volumes = tet_signed_volumes(verts, tets)
    vol = np.abs(volumes)
    cent = centroids
    if len(tets) > max_samples:
        # Queried in the sample's Z-order (neighbouring queries share tree nodes).
        cent = centroids[depth_sample(centroids, vol, int(max_samples))]
        vol = np.ones(len(cent))
    # Large leaves: a deep query's ball reaches many leaves, and fewer nodes cost less.
    dist, _ = cKDTree(samples, leafsize=64).query(cent)
    order = np.argsort(dist)
    cdf = np.cumsum(vol[order]) / vol.sum()
    return float(dist[order][min(np.searchsorted(cdf, percentile / 100.0), len(dist) - 1)])
