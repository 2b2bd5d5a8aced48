"""Placenta mask -> tetrahedral mesh: a deterministic lattice mesher and fTetWild.

:func:`mesh_mask` is the entry point.  ``method="lattice"`` (default) needs only numpy
and scipy and returns the same bits for the same input in every process:

1. a signed distance field (mm, positive inside) of the mask at the voxel centres, its
   0 level halfway between inside and outside centres, blurred in mm so that thick
   slices lose part of their staircase; the volume is padded with background first, so
   a mask cut by the field of view closes along the box face;
2. a body-centred cubic (BCC) lattice in world mm, spaced from the mask volume so that
   about ``target_tets`` tets result; the lattice tets whose centroid is inside are kept,
   as one face-connected piece without voids, and non-manifold vertices / edges of its
   boundary are repaired by adding the lattice star of the offending vertex;
3. boundary vertices are pulled onto the 0 level set along the field's gradient and the
   mesh is smoothed (interior: Laplacian, boundary: tangential Laplacian then projection),
   every move guarded so that no tet gets worse than a quality floor.

``method="ftetwild"`` is the marching-cubes + fTetWild path of
:mod:`torch_flatten.surface`, with fTetWild run in a child process whose working
directory is a private temporary folder (it writes ``__tracked_surface.stl`` into its
working directory), so the caller's process never changes directory.
"""
from __future__ import annotations

import os
import subprocess
import sys
import tempfile
import time

import numpy as np
import scipy.ndimage as ndi
import scipy.sparse as sp
import scipy.sparse.csgraph as csgraph

from .errors import InputError

__all__ = ["mesh_mask", "mask_sdf", "tet_quality", "boundary_manifold_defects",
           "field_of_view_cut", "METHODS", "DEFAULT_METHOD"]

METHODS = ("lattice", "ftetwild")
# Measured tets per (volume / edge^3) of fTetWild with coarsen=True on placenta-like slabs;
# turns a target tet count into an edge length (refined by one re-run if far off).
_TETS_PER_EDGE3 = 7.5
# Chosen by measurement (docs/meshing.md): deterministic, fastest, best worst tet.
DEFAULT_METHOD = "lattice"

# Blur of the signed distance field, in units of the coarsest voxel size (see docs/meshing.md).
DEFAULT_SIGMA_FACTOR = 0.5
# Mean-ratio quality floor a vertex move may not push a tet below (1 regular, 0 flat).
QUALITY_FLOOR = 0.4
MIN_TETS = 50
# Lattice tets are kept when their centroid lies inside the surface dilated by this
# fraction of the spacing: thin parts (rims thinner than a cell) keep their tets.
KEEP_OFFSET = 0.3
# BCC lattice: 12 tets per cube of edge L.
_TETS_PER_CELL = 12.0


# --------------------------------------------------------------------------------------
# Small geometry helpers (explicit arithmetic: no BLAS, so no thread-dependent rounding)
# --------------------------------------------------------------------------------------
def _apply(mat, vec, pts):
    """``pts @ mat.T + vec`` written out per column, (P, 3) -> (P, 3)."""
    pts = np.asarray(pts, np.float64)
    out = np.empty_like(pts)
    for r in range(3):
        out[:, r] = pts[:, 0] * mat[r, 0] + pts[:, 1] * mat[r, 1] + pts[:, 2] * mat[r, 2] + vec[r]
    return out


def _det3(a, b, c):
    """Row-wise det([a, b, c]) of (K, 3) arrays."""
    return (a[:, 0] * (b[:, 1] * c[:, 2] - b[:, 2] * c[:, 1])
            - a[:, 1] * (b[:, 0] * c[:, 2] - b[:, 2] * c[:, 0])
            + a[:, 2] * (b[:, 0] * c[:, 1] - b[:, 1] * c[:, 0]))


def _signed_volumes(verts, tets):
    p = verts[tets]
    return _det3(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0], p[:, 3] - p[:, 0]) / 6.0


_EDGES = np.array([[0, 1], [0, 2], [0, 3], [1, 2], [1, 3], [2, 3]])


def _mean_ratio(verts, tets):
    """(K,) signed mean-ratio quality ``12 (3|V|)^(2/3) / sum l^2``: 1 regular, 0 flat,
    negative for inverted tets."""
    p = verts[tets]
    vol = _det3(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0], p[:, 3] - p[:, 0]) / 6.0
    e = p[:, _EDGES[:, 1]] - p[:, _EDGES[:, 0]]
    l2 = (e * e).sum(axis=2).sum(axis=1)
    return np.sign(vol) * 12.0 * np.cbrt(3.0 * np.abs(vol)) ** 2 / np.maximum(l2, 1e-300)


def tet_quality(verts, tets):
    """Dihedral angles and radius ratio of every tet.

    Parameters
    ----------
    verts : (N, 3) float, tets : (K, 4) int (positively oriented).

    Returns
    -------
    min_dihedral_deg, max_dihedral_deg : (K,) smallest / largest of the six dihedral angles.
    radius_ratio : (K,) ``3 r_in / r_circ`` (1 for the regular tet, 0 for a flat one).
    """
    verts = np.asarray(verts, np.float64)
    p = verts[np.asarray(tets)]
    # Outward area vectors of the faces opposite vertex 0..3.
    faces = [(1, 2, 3), (0, 3, 2), (0, 1, 3), (0, 2, 1)]
    n = np.stack([np.cross(p[:, b] - p[:, a], p[:, c] - p[:, a]) for a, b, c in faces], 1)
    area2 = np.linalg.norm(n, axis=2)
    unit = n / np.maximum(area2, 1e-300)[..., None]
    pairs = [(0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (2, 3)]
    cos = np.stack([(unit[:, a] * unit[:, b]).sum(1) for a, b in pairs], 1)
    dihedral = 180.0 - np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))
    vol = np.abs(_det3(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0], p[:, 3] - p[:, 0])) / 6.0
    r_in = 3.0 * vol / np.maximum(0.5 * area2.sum(1), 1e-300)
    # Circumradius from the products of opposite edge lengths.
    l = np.linalg.norm(p[:, _EDGES[:, 1]] - p[:, _EDGES[:, 0]], axis=2)
    a, b, c = l[:, 0] * l[:, 5], l[:, 1] * l[:, 4], l[:, 2] * l[:, 3]
    prod = np.clip((a + b + c) * (a + b - c) * (a - b + c) * (-a + b + c), 0.0, None)
    r_circ = np.sqrt(prod) / np.maximum(24.0 * vol, 1e-300)
    return dihedral.min(1), dihedral.max(1), 3.0 * r_in / np.maximum(r_circ, 1e-300)


# --------------------------------------------------------------------------------------
# Topology helpers
# --------------------------------------------------------------------------------------
_LOCAL_FACES = np.array([[1, 2, 3], [0, 3, 2], [0, 1, 3], [0, 2, 1]])


def _face_keys(tets, n_verts):
    """(K*4,) int64 key of every tet face (sorted vertex triple) and the faces, (K*4, 3)."""
    f = tets[:, _LOCAL_FACES].reshape(-1, 3)
    s = np.sort(f, axis=1).astype(np.int64)
    n = np.int64(n_verts)
    return (s[:, 0] * n + s[:, 1]) * n + s[:, 2], f


def _boundary(tets, n_verts):
    """Outward boundary faces (F, 3) of positively oriented tets."""
    key, f = _face_keys(tets, n_verts)
    _, inv, cnt = np.unique(key, return_inverse=True, return_counts=True)
    return f[cnt[inv] == 1]


def _face_adjacency(tets, n_verts):
    """Sparse (K, K) tet-tet adjacency through shared faces."""
    key, _ = _face_keys(tets, n_verts)
    order = np.argsort(key, kind="stable")
    ks = key[order]
    same = np.flatnonzero(ks[1:] == ks[:-1])
    a, b = order[same] // 4, order[same + 1] // 4
    k = len(tets)
    return sp.coo_matrix((np.ones(len(a)), (a, b)), shape=(k, k)).tocsr()


def boundary_manifold_defects(tets, n_verts=None):
    """Non-manifold edges and vertices of the boundary of a tet set.

    Parameters
    ----------
    tets : (K, 4) int, positively oriented.
    n_verts : number of vertices (default ``tets.max() + 1``).

    Returns
    -------
    bad_edges : (E, 2) boundary edges in more than two boundary faces.
    bad_verts : (M,) boundary vertices whose boundary faces form more than one fan
        (edge-connected through the vertex), including the ends of ``bad_edges``.
    """
    tets = np.asarray(tets, np.int64)
    n = int(tets.max()) + 1 if n_verts is None else int(n_verts)
    bf = _boundary(tets, n)
    e = np.sort(bf[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
    ekey = e[:, 0] * n + e[:, 1]
    uk, inv, cnt = np.unique(ekey, return_inverse=True, return_counts=True)
    bad_edges = np.stack([uk[cnt > 2] // n, uk[cnt > 2] % n], 1)
    # Link of each vertex: for face (a, b, c), at a the link edge (a->b)-(a->c), etc.
    # Nodes are directed pairs (vertex, neighbour); fans are components of that graph.
    src = bf[:, [0, 1, 2]].ravel()
    nb1 = bf[:, [1, 2, 0]].ravel()
    nb2 = bf[:, [2, 0, 1]].ravel()
    k1, k2 = src * n + nb1, src * n + nb2
    nodes, ninv = np.unique(np.concatenate([k1, k2]), return_inverse=True)
    m = len(k1)
    g = sp.coo_matrix((np.ones(m), (ninv[:m], ninv[m:])), shape=(len(nodes),) * 2)
    _, comp = csgraph.connected_components(g, directed=False)
    owner = nodes // n
    fans = np.unique(np.stack([owner, comp], 1), axis=0)
    per_vertex = np.bincount(fans[:, 0], minlength=n)
    bad = np.union1d(np.flatnonzero(per_vertex > 1), bad_edges.ravel())
    return bad_edges, bad.astype(np.int64)


# --------------------------------------------------------------------------------------
# The signed distance field
# --------------------------------------------------------------------------------------
def mask_sdf(mask, zooms, *, sigma_mm=None, pad=None):
    """Blurred signed distance (mm, positive inside) of a mask, on a padded voxel grid.

    Parameters
    ----------
    mask : (X, Y, Z) bool.
    zooms : (3,) voxel sizes (mm).
    sigma_mm : Gaussian blur (mm, the same along every axis); default
        ``DEFAULT_SIGMA_FACTOR * max(zooms)``; 0 for none.
    pad : (3,) voxels of background added on each side; default enough for the blur and
        two voxels more.

    Returns
    -------
    field : (X + 2 pad0, ...) float64, the blurred signed distance; its 0 level lies
        halfway between inside and outside voxel centres on flat parts.
    offset : (3,) int, the index of voxel (0, 0, 0) of ``mask`` in ``field``.
    """
    zooms = np.asarray(zooms, np.float64)
    sigma_mm = DEFAULT_SIGMA_FACTOR * float(zooms.max()) if sigma_mm is None else float(sigma_mm)
    if pad is None:
        pad = np.ceil(3.0 * sigma_mm / zooms).astype(int) + 2
    pad = np.broadcast_to(np.asarray(pad, int), (3,))
    m = np.pad(np.asarray(mask, bool), [(p, p) for p in pad])
    d_in = ndi.distance_transform_edt(m, sampling=zooms)
    d_out = ndi.distance_transform_edt(~m, sampling=zooms)
    # Distances to the nearest centre of the other kind: the field is odd about the
    # midpoint between an inside and an outside centre, so its 0 level lies there (and a
    # symmetric blur keeps it there on flat parts).
    field = np.where(m, d_in, -d_out)
    if sigma_mm > 0:
        field = ndi.gaussian_filter(field, sigma=sigma_mm / zooms, mode="nearest", truncate=3.0)
    return field, pad


class _Field:
    """Trilinear sampling of a voxel-grid field at world points, with its gradient."""

    def __init__(self, field, affine, offset, outside):
        self.field = field
        aff = np.asarray(affine, np.float64)
        # world -> padded index: inverse affine, then the padding offset.
        inv = np.linalg.inv(aff)
        self.m = inv[:3, :3]
        self.t = inv[:3, 3] + np.asarray(offset, np.float64)
        self.outside = float(outside)
        self.h = 0.25 * float(np.linalg.norm(aff[:3, :3], axis=0).min())

    def index(self, pts):
        return _apply(self.m, self.t, pts)

    def __call__(self, pts):
        ijk = self.index(pts)
        return ndi.map_coordinates(self.field, ijk.T, order=1, mode="constant",
                                   cval=self.outside)

    def grad(self, pts):
        """(P, 3) central-difference gradient in world mm."""
        g = np.empty((len(pts), 3))
        for a in range(3):
            d = np.zeros(3)
            d[a] = self.h
            g[:, a] = (self(pts + d) - self(pts - d)) / (2.0 * self.h)
        return g

    def project(self, pts, iters=4):
        """Newton steps along the gradient onto the 0 level (step capped per iteration)."""
        x = np.array(pts, np.float64)
        for _ in range(iters):
            f = self(x)
            g = self.grad(x)
            g2 = np.maximum((g * g).sum(1), 1e-6)
            step = -(f / g2)[:, None] * g
            x = x + step
        return x


# --------------------------------------------------------------------------------------
# The BCC lattice
# --------------------------------------------------------------------------------------
def _bcc_lattice(lo, spacing, n):
    """BCC lattice tets over ``n`` (3,) cubes of edge ``spacing`` from corner ``lo``.

    Returns verts (V, 3) float64 and tets (K, 4) int64 (positively oriented).  Corner
    nodes come first ((n+1)^3, C order), then cube centres (n^3, C order); each pair of
    face-adjacent centres and each edge of their shared face make one tet.
    """
    nx, ny, nz = (int(x) for x in n)
    g = np.stack(np.meshgrid(np.arange(nx + 1), np.arange(ny + 1), np.arange(nz + 1),
                             indexing="ij"), -1).reshape(-1, 3).astype(np.float64)
    c = np.stack(np.meshgrid(np.arange(nx), np.arange(ny), np.arange(nz), indexing="ij"),
                 -1).reshape(-1, 3).astype(np.float64) + 0.5
    verts = np.concatenate([g, c]) * spacing + np.asarray(lo, np.float64)
    n_corner = (nx + 1) * (ny + 1) * (nz + 1)

    def corner(i, j, k):
        return (i * (ny + 1) + j) * (nz + 1) + k

    def centre(i, j, k):
        return n_corner + (i * ny + j) * nz + k

    ci, cj, ck = np.meshgrid(np.arange(nx), np.arange(ny), np.arange(nz), indexing="ij")
    out = []
    for a in range(3):
        cell = [ci, cj, ck]
        sel = cell[a] < (nx, ny, nz)[a] - 1
        i, j, k = (x[sel] for x in cell)
        e = [0, 0, 0]
        e[a] = 1
        c0 = centre(i, j, k)
        c1 = centre(i + e[0], j + e[1], k + e[2])
        b, d = [x for x in range(3) if x != a]
        square = [(0, 0), (1, 0), (1, 1), (0, 1)]
        for q in range(4):
            ends = []
            for s in (square[q], square[(q + 1) % 4]):
                off = [0, 0, 0]
                off[a] = 1
                off[b], off[d] = s
                ends.append(corner(i + off[0], j + off[1], k + off[2]))
            out.append(np.stack([c0, c1, ends[0], ends[1]], 1))
    tets = np.concatenate(out).astype(np.int64)
    neg = _signed_volumes(verts, tets) < 0
    tets[neg, 2], tets[neg, 3] = tets[neg, 3].copy(), tets[neg, 2].copy()
    return verts, tets


def _select_tets(inside, tets, n_verts, adjacency, lattice_boundary):
    """Kept tets: largest face-connected piece of ``inside``, voids filled, boundary
    repaired to a 2-manifold by adding the lattice star of each defective vertex.

    Returns a (K,) bool selection over the lattice tets.
    """
    keep = inside.copy()
    star = None
    for _ in range(50):
        keep = _largest_piece(keep, adjacency)
        keep = _fill_voids(keep, adjacency, lattice_boundary)
        _, bad = boundary_manifold_defects(tets[keep], n_verts)
        if len(bad) == 0:
            return keep
        if star is None:
            rows = np.repeat(np.arange(len(tets)), 4)
            star = sp.coo_matrix((np.ones(rows.size, bool), (tets.ravel(), rows)),
                                 shape=(n_verts, len(tets))).tocsr()
        keep = keep | (star[bad].sum(axis=0).A1 > 0)
    raise RuntimeError("lattice boundary repair did not converge")


def _largest_piece(keep, adjacency):
    idx = np.flatnonzero(keep)
    _, comp = csgraph.connected_components(adjacency[idx][:, idx], directed=False)
    sizes = np.bincount(comp)
    out = np.zeros_like(keep)
    out[idx[comp == np.argmax(sizes)]] = True
    return out


def _fill_voids(keep, adjacency, lattice_boundary):
    idx = np.flatnonzero(~keep)
    _, comp = csgraph.connected_components(adjacency[idx][:, idx], directed=False)
    exterior = np.unique(comp[lattice_boundary[idx]])
    out = keep.copy()
    out[idx[~np.isin(comp, exterior)]] = True
    return out


# --------------------------------------------------------------------------------------
# Guarded vertex moves
# --------------------------------------------------------------------------------------
def _guarded_move(verts, tets, target, movable, floor=QUALITY_FLOOR, halvings=6):
    """Move ``movable`` vertices towards ``target`` as far as quality allows.

    A tet may not end below ``min(its quality before, floor)``; vertices of a tet that
    would, retry with half their step, and after ``halvings`` stay put (the old
    positions are valid, so the loop always ends with a valid mesh).
    """
    q0 = _mean_ratio(verts, tets)
    allowed = np.minimum(q0, floor)
    step = np.where(movable, 1.0, 0.0)
    delta = target - verts
    for it in range(halvings + 1):
        new = verts + step[:, None] * delta
        bad = _mean_ratio(new, tets) < allowed
        if not bad.any():
            return new
        culprits = np.zeros(len(verts), bool)
        culprits[tets[bad].ravel()] = True
        culprits &= step > 0
        step[culprits] = 0.0 if it == halvings - 1 else step[culprits] * 0.5
    return verts + step[:, None] * delta


def _neighbour_mean(edges, n, pts):
    """(N, 3) mean of edge neighbours' positions (sparse sum, fixed order)."""
    a = np.concatenate([edges[:, 0], edges[:, 1]])
    b = np.concatenate([edges[:, 1], edges[:, 0]])
    adj = sp.csr_matrix((np.ones(len(a)), (a, b)), shape=(n, n))
    deg = np.asarray(adj.sum(axis=1)).ravel()
    return (adj @ pts) / np.maximum(deg, 1)[:, None]


def _peel_slivers(verts, tets, max_dihedral_deg=15.0, rounds=4):
    """Remove flat boundary tets (two or three faces on the boundary, a dihedral angle
    below ``max_dihedral_deg``): after snapping they lie in the surface and add nothing
    but a sliver.  A removal that would make the boundary non-manifold or split the mesh
    is undone.

    Returns the kept tets (K', 4) and the used vertices' new indices ((N,) -1 unused).
    """
    n = len(verts)
    for _ in range(rounds):
        key, _f = _face_keys(tets, n)
        _, inv, cnt = np.unique(key, return_inverse=True, return_counts=True)
        n_bface = (cnt[inv] == 1).reshape(-1, 4).sum(1)
        dmin, _, _ = tet_quality(verts, tets)
        cand = (n_bface >= 2) & (dmin < max_dihedral_deg)
        if not cand.any():
            break
        keep = ~cand
        for _ in range(10):
            _, bad = boundary_manifold_defects(tets[keep], n)
            if len(bad) == 0:
                break
            touch = np.isin(tets, bad).any(axis=1) & cand & ~keep
            keep |= touch
        adjacency = _face_adjacency(tets[keep], n)
        n_comp, _ = csgraph.connected_components(adjacency, directed=False)
        if len(bad) or n_comp > 1 or keep.all():
            break
        tets = tets[keep]
    used, tets = np.unique(tets, return_inverse=True)
    remap = np.full(n, -1, np.int64)
    remap[used] = np.arange(len(used))
    return tets.reshape(-1, 4).astype(np.int64), remap


def _snap_and_smooth(verts, tets, field, rounds):
    """Boundary vertices onto the 0 level, then ``rounds`` of guarded smoothing."""
    n = len(verts)
    bf = _boundary(tets, n)
    on_b = np.zeros(n, bool)
    on_b[bf.ravel()] = True
    bidx = np.flatnonzero(on_b)
    all_edges = np.unique(np.sort(tets[:, _EDGES].reshape(-1, 2), axis=1), axis=0)
    b_edges = np.unique(np.sort(bf[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1), axis=0)

    def snapped(x):
        t = x.copy()
        t[bidx] = field.project(x[bidx])
        return t

    for _ in range(3):
        verts = _guarded_move(verts, tets, snapped(verts), on_b)
    for _ in range(rounds):
        # Interior: Laplacian.  Boundary: mean of boundary neighbours, then projected.
        target = _neighbour_mean(all_edges, n, verts)
        bmean = _neighbour_mean(b_edges, n, verts)
        target[bidx] = field.project(bmean[bidx])
        verts = _guarded_move(verts, tets, target, np.ones(n, bool))
        verts = _guarded_move(verts, tets, snapped(verts), on_b)
    return verts, bf


# --------------------------------------------------------------------------------------
# The lattice mesher
# --------------------------------------------------------------------------------------
def _mesh_lattice(mask, affine, target_tets, path, *, sigma_mm=None, smooth_rounds=6,
                  spacing_mm=None, max_refits=2, tolerance=0.1,
                  keep_offset=KEEP_OFFSET):
    zooms = np.linalg.norm(affine[:3, :3], axis=0)
    # Crop to the mask's box: the distance transforms then cost what the placenta needs.
    nz = np.nonzero(mask)
    lo_i = np.array([x.min() for x in nz])
    hi_i = np.array([x.max() for x in nz]) + 1
    crop = mask[lo_i[0]:hi_i[0], lo_i[1]:hi_i[1], lo_i[2]:hi_i[2]]
    sdf, offset = mask_sdf(crop, zooms, sigma_mm=sigma_mm)
    field = _Field(sdf, affine, offset - lo_i, outside=float(sdf.min()))
    volume = float(mask.sum()) * float(np.prod(zooms))
    # World box of the mask (its voxels' outer faces).
    corners = np.array(np.meshgrid(*[[l - 0.5, h - 0.5] for l, h in zip(lo_i, hi_i)],
                                   indexing="ij")).reshape(3, -1).T
    world = _apply(affine[:3, :3], affine[:3, 3], corners)
    wlo, whi = world.min(0), world.max(0)
    spacing = (float(spacing_mm) if spacing_mm is not None
               else (_TETS_PER_CELL * volume / max(int(target_tets), 1)) ** (1.0 / 3.0))
    for attempt in range(max_refits + 1):
        n_cells = np.ceil((whi - wlo) / spacing).astype(int) + 2
        lo = 0.5 * (wlo + whi) - 0.5 * n_cells * spacing
        lv, lt = _bcc_lattice(lo, spacing, n_cells)
        centroid = lv[lt].mean(axis=1)
        inside = field(centroid) > -keep_offset * spacing
        if not inside.any():
            raise InputError(path, "mask too small to mesh: no lattice tet lies inside it "
                                   f"(lattice spacing {spacing:.3g} mm)")
        adjacency = _face_adjacency(lt, len(lv))
        deg = np.asarray(adjacency.sum(axis=1)).ravel() + np.asarray(adjacency.sum(axis=0)).ravel()
        keep = _select_tets(inside, lt, len(lv), adjacency, deg < 4)
        k = int(keep.sum())
        if spacing_mm is not None or abs(k / target_tets - 1.0) <= tolerance or attempt == max_refits:
            break
        spacing *= (k / target_tets) ** (1.0 / 3.0)
    tets = lt[keep]
    used, tets = np.unique(tets, return_inverse=True)
    tets = tets.reshape(-1, 4).astype(np.int64)
    verts = lv[used]
    verts, _ = _snap_and_smooth(verts, tets, field, 2)
    tets, remap = _peel_slivers(verts, tets)
    verts = verts[remap >= 0]
    verts, bf = _snap_and_smooth(verts, tets, field, smooth_rounds)
    residual = np.abs(field(verts[np.unique(bf)]))
    return verts, tets, {"spacing_mm": float(spacing), "lattice_tries": attempt + 1,
                         "sigma_mm": float(DEFAULT_SIGMA_FACTOR * zooms.max()
                                           if sigma_mm is None else sigma_mm),
                         "boundary_residual_max_mm": float(residual.max()),
                         "boundary_residual_rms_mm": float(np.sqrt((residual ** 2).mean()))}


# --------------------------------------------------------------------------------------
# fTetWild in a child process
# --------------------------------------------------------------------------------------
_CHILD = r"""
import sys, numpy as np, pytetwild
a = np.load("in.npz")
v, t = pytetwild.tetrahedralize(a["verts"], a["faces"].astype(np.int32),
                                edge_length_fac=float(a["fac"]), epsilon=float(a["eps"]),
                                coarsen=True, num_threads=int(a["threads"]), quiet=True)
np.savez("out.npz", verts=np.asarray(v, np.float64), tets=np.asarray(t, np.int64))
"""


def _tetwild_child(verts, faces, edge_length_fac, epsilon, num_threads, path):
    """One fTetWild run in a child process whose cwd is a private temporary folder."""
    with tempfile.TemporaryDirectory(prefix="torch_flatten_tetwild_") as tmp:
        np.savez(os.path.join(tmp, "in.npz"), verts=verts, faces=faces, fac=edge_length_fac,
                 eps=epsilon, threads=num_threads)
        r = subprocess.run([sys.executable, "-c", _CHILD], cwd=tmp, capture_output=True,
                           text=True)
        if r.returncode != 0:
            tail = (r.stderr or r.stdout).strip().splitlines()[-1:] or ["no message"]
            raise InputError(path, f"tetrahedral meshing failed (fTetWild exit status "
                                   f"{r.returncode}: {tail[0]})")
        with np.load(os.path.join(tmp, "out.npz")) as z:
            return z["verts"], z["tets"]


def _mesh_ftetwild(mask, affine, target_tets, path, *, epsilon=3e-3, max_tries=2,
                   tolerance=0.5, num_threads=0, sigma_mm=None):
    from .surface import clean_surface, extract_surface

    zooms = np.linalg.norm(affine[:3, :3], axis=0)
    sigma_mm = float(zooms.min()) if sigma_mm is None else float(sigma_mm)
    field_ = ndi.gaussian_filter(np.asarray(mask, np.float32), sigma=sigma_mm / zooms,
                                 mode="constant")
    sv, sf = extract_surface(field_, affine)
    sv, sf = clean_surface(sv, sf, path)
    vol = abs(float(_signed_volumes(np.vstack([sv, sv[:1] * 0]),
                                    np.column_stack([sf, np.full(len(sf), len(sv))])).sum()))
    diag = float(np.linalg.norm(sv.max(0) - sv.min(0)))
    edge = (vol * _TETS_PER_EDGE3 / max(int(target_tets), 1)) ** (1.0 / 3.0)
    best = None
    for tries in range(1, max_tries + 1):
        v, t = _tetwild_child(sv, sf, edge / diag, epsilon, num_threads, path)
        n = len(t)
        if best is None or abs(np.log(max(n, 1) / target_tets)) < abs(np.log(max(len(best[1]), 1) / target_tets)):
            best = (v, t, edge)
        if n > 0 and abs(n / target_tets - 1.0) <= tolerance:
            break
        edge = edge * (max(n, 1) / target_tets) ** (1.0 / 3.0)
    v, t, edge = best
    if len(t) < MIN_TETS:
        raise InputError(path, f"mask too small to mesh: fTetWild returned {len(t)} tets")
    used, t = np.unique(t, return_inverse=True)
    v, t = v[used], t.reshape(-1, 4).astype(np.int64)
    neg = _signed_volumes(v, t) < 0
    t[neg, 2], t[neg, 3] = t[neg, 3].copy(), t[neg, 2].copy()
    return v, t, {"spacing_mm": float(edge), "tries": tries, "surface_vertices": int(len(sv)),
                  "surface_faces": int(len(sf))}


# --------------------------------------------------------------------------------------
# Public entry point
# --------------------------------------------------------------------------------------
def field_of_view_cut(verts, tets, affine, shape, tol_vox=0.1):
    """Boundary vertices on a face of the volume box, and the area of the cut faces.

    Parameters
    ----------
    verts : (N, 3) world mm; tets : (K, 4) positively oriented.
    affine : (4, 4) voxel -> world mm of the grid; shape : its (X, Y, Z).
    tol_vox : a boundary vertex is on the cut when it lies within this many voxels of
        the outermost voxel-centre plane, or beyond it.

    Returns
    -------
    cut_vertices : (M,) int64 indices; area_mm2 : float, of the boundary faces whose
        three vertices are all on the cut.
    """
    bf = _boundary(tets, len(verts))
    bverts = np.unique(bf)
    inv = np.linalg.inv(affine)
    ijk = _apply(inv[:3, :3], inv[:3, 3], verts)
    hi = np.asarray(shape, np.float64) - 1.0
    on_cut = np.zeros(len(verts), bool)
    on_cut[bverts] = ((ijk[bverts] <= tol_vox) | (ijk[bverts] >= hi - tol_vox)).any(axis=1)
    cut_faces = bf[on_cut[bf].all(axis=1)]
    p = verts[cut_faces]
    area = 0.5 * np.linalg.norm(np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]), axis=1).sum()
    return np.flatnonzero(on_cut).astype(np.int64), float(area)


def mesh_mask(mask, affine, *, target_tets=6500, method="lattice", path="segmentation",
              cut_tol_vox=0.1, **options):
    """Tetrahedral mesh of a cleaned placenta mask, in world mm.

    Parameters
    ----------
    mask : (X, Y, Z) bool, the cleaned mask (one piece, holes filled).  It may touch the
        volume border (a placenta cut by the field of view): the outside of the volume
        counts as outside, so the mesh closes along the box face.
    affine : (4, 4) voxel index -> world mm (oblique, anisotropic, det < 0 all fine).
    target_tets : about how many tets (lattice: within ~10 %).
    method : ``"lattice"`` (deterministic, default) or ``"ftetwild"``.
    path : the file named in :class:`InputError`.
    cut_tol_vox : a boundary vertex is on the cut when it lies within this many voxels
        of the outermost voxel-centre plane, or beyond it.
    options : lattice: ``sigma_mm`` (blur of the distance field, default half the
        coarsest voxel size), ``smooth_rounds`` (6), ``spacing_mm`` (fixes the lattice
        spacing), ``max_refits`` (2), ``tolerance`` (0.1).  ftetwild: ``epsilon``,
        ``max_tries``, ``tolerance``, ``num_threads``, ``sigma_mm`` (as
        ``preprocess_mask``).

    Returns
    -------
    verts : (N, 3) float64 world mm, every vertex used.
    tets : (K, 4) int64, positively oriented.
    info : dict with ``method``, ``n_tets``, ``n_verts``, ``target_tets``, ``spacing_mm``
        (lattice spacing or fTetWild edge length), ``seconds``, ``min_dihedral_deg``,
        ``max_dihedral_deg``, ``min_radius_ratio``, ``cut_vertices`` ((M,) int64 indices
        of boundary vertices on a face of the volume box), ``cut_area_mm2``, and the
        method's own figures.

    Raises
    ------
    InputError : empty / too small mask, bad affine or shapes, meshing failure.
    """
    t0 = time.perf_counter()
    mask = np.asarray(mask)
    if mask.ndim != 3:
        raise InputError(path, f"mask must be 3D, got shape {mask.shape}")
    mask = mask.astype(bool, copy=False)
    affine = np.asarray(affine, np.float64)
    if affine.shape != (4, 4) or not np.isfinite(affine).all() \
            or abs(np.linalg.det(affine[:3, :3])) < 1e-12:
        raise InputError(path, "the affine (voxel -> world) must be a finite, invertible 4x4")
    if not mask.any():
        raise InputError(path, "empty mask: nothing to mesh")
    if method == "lattice":
        verts, tets, extra = _mesh_lattice(mask, affine, int(target_tets), path, **options)
    elif method == "ftetwild":
        verts, tets, extra = _mesh_ftetwild(mask, affine, int(target_tets), path, **options)
    else:
        raise ValueError(f"unknown method {method!r}; expected one of {METHODS}")
    if len(tets) < MIN_TETS:
        raise InputError(path, f"mask too small to mesh: {len(tets)} tets")
    dmin, dmax, rr = tet_quality(verts, tets)
    cut, cut_area = field_of_view_cut(verts, tets, affine, mask.shape, cut_tol_vox)
    info = {"method": method, "n_tets": int(len(tets)), "n_verts": int(len(verts)),
            "target_tets": int(target_tets), **extra,
            "min_dihedral_deg": float(dmin.min()), "max_dihedral_deg": float(dmax.max()),
            "min_radius_ratio": float(rr.min()), "cut_vertices": cut,
            "cut_area_mm2": cut_area, "seconds": time.perf_counter() - t0}
    return verts, tets, info
