"""Synthetic placentas with known ground truth.

``curved_slab_mesh`` builds a tet mesh directly (no meshing library): an elliptic slab of
thickness ``2 * half_thickness`` on a structured grid, split into 6 tets per cell
(conforming Kuhn split), bent into the scanner by a known map.  The flat coordinates are
the ground-truth template coordinates.
"""
from __future__ import annotations

import itertools

import numpy as np

__all__ = ["curved_slab_mesh", "bend_points"]

# Kuhn split of the unit cube: one tet per permutation of the axes, all sharing the
# diagonal (0,0,0)-(1,1,1); neighbouring cubes then share faces exactly.
_CORNER = {c: i for i, c in enumerate(itertools.product((0, 1), repeat=3))}
_KUHN = []
for perm in itertools.permutations(range(3)):
    path = [(0, 0, 0)]
    for ax in perm:
        nxt = list(path[-1]); nxt[ax] = 1; path.append(tuple(nxt))
    _KUHN.append([_CORNER[p] for p in path])
_KUHN = np.array(_KUHN)


def bend_points(flat: np.ndarray, shape: str = "bowl", radius: float = 60.0) -> np.ndarray:
    """Map flat template points (u, v, w) into a curved in-vivo shape.

    Parameters
    ----------
    flat : (P, 3) points, ``w`` the height (fetal side ``w > 0``).
    shape : ``"bowl"`` (spherical cap), ``"wrap"`` (cylinder about the y axis),
        ``"flat"`` (identity).
    radius : radius of curvature (mm) of the mid-surface; the centre of curvature lies on
        the fetal side, so the maternal side is convex.

    Returns
    -------
    (P, 3) bent points.  The map is an isometry of the mid-surface (wrap) or close to one
    (bowl) and is orientation preserving.
    """
    u, v, w = flat.T
    r = radius - w
    if shape == "flat":
        return flat.copy()
    if shape == "wrap":
        th = u / radius
        return np.stack([r * np.sin(th), v, radius - r * np.cos(th)], axis=1)
    if shape == "bowl":
        rho = np.hypot(u, v)
        th = rho / radius
        scale = np.where(rho > 0, np.sin(th) / np.where(rho > 0, rho, 1.0), 1.0 / radius)
        return np.stack([r * scale * u, r * scale * v, radius - r * np.cos(th)], axis=1)
    raise ValueError(f"unknown shape {shape!r}; expected 'bowl', 'wrap' or 'flat'")


def curved_slab_mesh(semi_axes=(60.0, 40.0), half_thickness=9.0, spacing=6.0, layers=3,
                     shape="bowl", radius=60.0):
    """An elliptic slab tet mesh bent into a curved placenta-like shape.

    Parameters
    ----------
    semi_axes : (a, b) ellipse semi-axes of the flat disc (mm).
    half_thickness : half height of the flat slab (mm); the true ``h``.
    spacing : in-plane grid spacing (mm).
    layers : number of cell layers through the thickness.
    shape, radius : see :func:`bend_points`.

    Returns
    -------
    verts : (N, 3) bent positions (mm).
    tets : (K, 4) int64, positively oriented.
    truth : dict with ``flat`` (N, 3) true template coordinates, ``labels`` (N,) int
        (1 fetal top, 2 maternal bottom, 3 side wall, 0 interior) and ``h``.
    """
    a, b = semi_axes
    nx, ny = int(np.ceil(a / spacing)), int(np.ceil(b / spacing))
    xs = np.arange(-nx, nx + 1) * spacing
    ys = np.arange(-ny, ny + 1) * spacing
    zs = np.linspace(-half_thickness, half_thickness, layers + 1)
    gx, gy, gz = np.meshgrid(xs, ys, zs, indexing="ij")
    grid = np.stack([gx, gy, gz], -1).reshape(-1, 3)
    idx = np.arange(len(grid)).reshape(len(xs), len(ys), len(zs))
    cx = 0.5 * (xs[:-1] + xs[1:])
    cy = 0.5 * (ys[:-1] + ys[1:])
    inside = (cx[:, None] / a) ** 2 + (cy[None, :] / b) ** 2 <= 1.0
    ii, jj = np.nonzero(inside)
    cells = []
    for k in range(layers):
        corners = np.stack([idx[ii + dx, jj + dy, k + dz] for dx, dy, dz in _CORNER], 1)
        cells.append(corners)
    corners = np.concatenate(cells)                       # (C, 8)
    tets = corners[:, _KUHN].reshape(-1, 4)
    used = np.unique(tets)
    remap = np.full(len(grid), -1)
    remap[used] = np.arange(len(used))
    tets = remap[tets]
    flat = grid[used]
    verts = bend_points(flat, shape, radius)
    e = verts[tets[:, 1:]] - verts[tets[:, :1]]
    neg = np.linalg.det(e) < 0
    tets[neg, 2], tets[neg, 3] = tets[neg, 3].copy(), tets[neg, 2].copy()
    top = np.isclose(flat[:, 2], half_thickness)
    bottom = np.isclose(flat[:, 2], -half_thickness)
    # Side walls: vertices on the boundary of the cell footprint, not on top or bottom.
    from .mesh import boundary_faces
    bverts = np.zeros(len(flat), bool)
    bverts[boundary_faces(tets).ravel()] = True
    labels = np.zeros(len(flat), np.int64)
    labels[bverts] = 3
    labels[top] = 1
    labels[bottom] = 2
    return verts, tets.astype(np.int64), {"flat": flat, "labels": labels, "h": half_thickness}
