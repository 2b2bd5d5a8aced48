"""Rigid alignment of the rest mesh with the template axes (centre + principal axes).

The template's z axis is the thickness direction with the fetal side up.  The paper
aligns principal axes; with side labels at hand the thickness direction is taken from the
area-weighted mean normals (fetal minus maternal), which stays right for strongly bent
shapes where the smallest principal axis may not be the thickness; PCA is the fallback.
"""
from __future__ import annotations

import numpy as np

from .mesh import TetMesh
from .template import FETAL, MATERNAL

__all__ = ["template_frame"]


def template_frame(mesh: TetMesh, labels=None):
    """Centre and rotation that put ``mesh`` in template axes.

    Returns
    -------
    center : (3,) volume-weighted centroid.
    rotation : (3, 3) proper rotation (det +1); aligned points are
        ``(verts - center) @ rotation.T``; rows are the template x, y, z axes.
    """
    vol = mesh.volumes()
    cent = mesh.tet_centroids()
    center = vol @ cent / vol.sum()
    d = cent - center
    cov = (d * vol[:, None]).T @ d / vol.sum()
    _, evecs = np.linalg.eigh(cov)                 # ascending variances
    z = evecs[:, 0]
    if labels is not None:
        areas = mesh.boundary_vertex_areas()
        an = mesh.boundary_vertex_normals() * areas[:, None]
        up = an[labels == FETAL].sum(0) - an[labels == MATERNAL].sum(0)
        total = np.abs(areas[(labels == FETAL) | (labels == MATERNAL)]).sum()
        if np.linalg.norm(up) > 0.2 * total:
            z = up / np.linalg.norm(up)
        elif up @ z < 0:
            z = -z
    # In-plane axes: principal axes of the centroids projected on the plane normal to z.
    proj = d - np.outer(d @ z, z)
    cov2 = (proj * vol[:, None]).T @ proj
    w, v = np.linalg.eigh(cov2)
    x = v[:, 2] - (v[:, 2] @ z) * z
    x /= np.linalg.norm(x)
    # Deterministic sign: the in-plane long axis points towards the heavier half.
    if ((proj @ x) ** 3 * vol).sum() < 0:
        x = -x
    y = np.cross(z, x)
    return center, np.stack([x, y, z])
