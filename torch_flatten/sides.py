"""Fetal / maternal / rim labelling of the boundary by spectral clustering (Sec. 2.2).

Affinity ``w_ij = exp(gamma * n_i . n_j)`` between boundary vertices at most ``ring``
edges apart, the normalised Laplacian ``L = I - D^-1/2 W D^-1/2``, and the sign of its
second eigenvector.  The cluster with more boundary area on its convex hull is maternal
(the uterine side is the convex one; the paper counts hull vertices).  The rim starts
as the vertices with a neighbour in the other cluster and is dilated to a geodesic width
along the boundary; stray pieces of a side beyond it join it, and it is widened until
neither side falls apart into larger pieces.

Which cluster is maternal is a vote, and on a nearly flat or saddle-shaped placenta both
sides reach the hull about equally: the vote's margin is reported (``side_margin``), a
margin under :data:`SIDE_MARGIN` is flagged ``ambiguous``, and :func:`swap_sides` lets a
user who has looked at the result turn it over.
"""
from __future__ import annotations

import numpy as np
import scipy.sparse as sp
import scipy.sparse.csgraph as csgraph
import scipy.sparse.linalg as spla
from scipy.spatial import ConvexHull

from .mesh import TetMesh
from .template import FETAL, INTERIOR, MATERNAL, RIM

__all__ = ["boundary_adjacency", "spectral_bipartition", "label_sides", "swap_sides",
           "absorb_small_islands", "SIDE_MARGIN", "ISLAND_SHARE"]

# Below this difference of hull-area shares (maternal minus fetal, out of 1) the choice of
# the maternal side is flagged as ambiguous.  Phantom caps, wraps and folds scored 0.76-1.0,
# a flat disc 0.0.
SIDE_MARGIN = 0.2

# Pieces of a side (rim removed) with less than this share of the side's largest piece's
# area are stray vertices, not a second lobe: they join the rim.
ISLAND_SHARE = 0.05


def boundary_adjacency(faces: np.ndarray, n: int, weighted_verts=None) -> sp.csr_matrix:
    """(n, n) symmetric adjacency of the boundary edge graph (edge length as value if
    ``weighted_verts`` (n, 3) is given, else 1)."""
    i = faces[:, [0, 1, 2]].ravel()
    j = faces[:, [1, 2, 0]].ravel()
    if weighted_verts is None:
        w = np.ones(len(i))
    else:
        w = np.linalg.norm(weighted_verts[i] - weighted_verts[j], axis=1)
    a = sp.coo_matrix((w, (i, j)), shape=(n, n)).tocsr()
    a = a.maximum(a.T)
    return a


def spectral_bipartition(normals: np.ndarray, adjacency: sp.csr_matrix, gamma: float = 20.0,
                         ring: int = 3) -> np.ndarray:
    """Split vertices in two by the 2nd eigenvector of the normalised Laplacian.

    Parameters
    ----------
    normals : (M, 3) unit normals.
    adjacency : (M, M) boundary edge graph.
    gamma : affinity sharpness.
    ring : neighbourhood size in edges.

    Returns
    -------
    (M,) bool, one cluster ``True``.
    """
    m = len(normals)
    step = (adjacency != 0).astype(np.float64) + sp.identity(m, format="csr")
    reach = step.copy()
    for _ in range(ring - 1):
        reach = (reach @ step).astype(bool).astype(np.float64)
    reach = sp.triu(reach, k=1).tocoo()
    # exp(gamma (n.n - 1)): the constant factor exp(-gamma) cancels in the normalisation.
    w = np.exp(gamma * (np.einsum("ij,ij->i", normals[reach.row], normals[reach.col]) - 1.0))
    wmat = sp.coo_matrix((w, (reach.row, reach.col)), shape=(m, m)).tocsr()
    wmat = wmat + wmat.T
    d = np.asarray(wmat.sum(axis=1)).ravel()
    dinv = 1.0 / np.sqrt(np.maximum(d, 1e-300))
    s = sp.diags(dinv) @ wmat @ sp.diags(dinv)
    # The largest eigenvalue of S (the smallest of L = I - S) is 1, with eigenvector
    # sqrt(d).  Deflate it and take the top of what is left: the 2nd eigenvector of L.
    # Asking ARPACK for the top two of S instead misses the 2nd when it lies within ~tol
    # of 1, i.e. exactly when the two sides are nearly disconnected (a sharp-edged slab:
    # 1 - 1.1e-5, returned the 3rd eigenvector, which splits the side wall off).
    u = np.sqrt(np.maximum(d, 0.0))
    u /= np.linalg.norm(u)
    deflated = spla.LinearOperator((m, m), matvec=lambda x: s @ x - u * (u @ x),
                                   dtype=np.float64)
    v0 = np.cos(np.arange(m) * 0.7) + 1.5         # deterministic start vector
    v0 -= u * (u @ v0)
    # tol 1e-6: only the sign pattern is used; identical labels to 1e-10 on a 289k-tet
    # mesh, 2.5x faster (1e-5 already moved 0.04% of the labels).
    vals, vecs = spla.eigsh(deflated, k=2, which="LA", v0=v0, tol=1e-6, maxiter=20 * m)
    second = vecs[:, np.argmax(vals)] * dinv
    return second > 0


def hull_distance(points: np.ndarray, merge: float = 0.0, chunk: int = 4096) -> np.ndarray:
    """(P,) distance of each point to the surface of the points' convex hull (>= 0).

    ``merge > 0`` lets qhull merge facets whose centrums lie within ``merge`` of each
    other's planes (option ``C-merge``): distances then err by up to ``merge``, and a dense
    smooth hull has a hundred facets instead of tens of thousands.
    """
    hull = ConvexHull(points, qhull_options=f"C-{merge:g}") if merge > 0 else ConvexHull(points)
    eq = hull.equations                               # n . x + d <= 0 inside, |n| = 1
    out = np.empty(len(points))
    for i in range(0, len(points), chunk):
        out[i:i + chunk] = -(points[i:i + chunk] @ eq[:, :3].T + eq[:, 3]).max(axis=1)
    return np.maximum(out, 0.0)


def label_sides(mesh: TetMesh, rim_width: float, gamma: float = 20.0, ring: int = 3,
                max_widen: int = 6, hull_tol: float | None = None):
    """Vertex labels 0 interior, 1 fetal, 2 maternal, 3 rim.

    Parameters
    ----------
    mesh : the rest mesh.
    rim_width : geodesic half width of the rim along the boundary (mm), e.g. 5 voxels.
    gamma, ring : spectral clustering parameters.
    max_widen : how many times the rim may grow by ``rim_width / 2`` to keep each side in
        one piece.
    hull_tol : distance (mm) within which boundary area counts as on the convex hull
        (default ``rim_width / 5``, one voxel for the default rim).

    Returns
    -------
    labels : (N,) int64.
    info : dict with ``rim_width`` used, cluster sizes, ``hull_area_share`` (maternal,
        fetal), ``side_margin`` (their difference) and ``ambiguous`` (margin below
        :data:`SIDE_MARGIN`).
    """
    faces = mesh.boundary_faces
    bv = np.unique(faces)
    local = np.full(mesh.n_verts, -1)
    local[bv] = np.arange(len(bv))
    lf = local[faces]
    normals = mesh.boundary_vertex_normals()[bv]
    adj = boundary_adjacency(lf, len(bv))
    cluster = spectral_bipartition(normals, adj, gamma, ring)
    maternal = cluster
    # Rim seeds: vertices with a neighbour in the other cluster.
    coo = adj.tocoo()
    cross = maternal[coo.row] != maternal[coo.col]
    seeds = np.unique(coo.row[cross])
    lengths = boundary_adjacency(lf, len(bv), mesh.verts[bv])
    dist = (csgraph.dijkstra(lengths, directed=False, indices=seeds, min_only=True)
            if len(seeds) else np.full(len(bv), np.inf))
    areas = mesh.boundary_vertex_areas()[bv]
    width = rim_width
    for _ in range(max_widen + 1):
        rim = dist <= width
        # A stray vertex or two of one cluster beyond the rim (common on fTetWild meshes)
        # joins the rim, rather than widening the whole rim to swallow it.
        rim, absorbed = absorb_small_islands(adj, rim, maternal, areas, ISLAND_SHARE)
        if _sides_connected(adj, rim, maternal) or rim.all():
            break
        width += 0.5 * rim_width
    # The maternal side is the convex one (on the uterine wall): the cluster with more
    # boundary area on the convex hull, rim excluded.  Area within a tolerance of the hull
    # surface rather than a count of hull vertices: on a cylinder-like side qhull keeps
    # only the ends of the rulings, next to the rim, and the count becomes a coin toss.
    tol = hull_tol if hull_tol is not None else rim_width / 5.0
    near = hull_distance(mesh.verts[bv], merge=0.2 * tol) <= tol
    score = [float((areas * (near & ~rim & side)).sum()) for side in (cluster, ~cluster)]
    maternal = cluster if score[0] >= score[1] else ~cluster
    labels = np.full(mesh.n_verts, INTERIOR, np.int64)
    labels[bv] = np.where(rim, RIM, np.where(maternal, MATERNAL, FETAL))
    share = [x / max(sum(score), 1e-300) for x in (score if maternal is cluster else score[::-1])]
    margin = float(share[0] - share[1])
    info = {"rim_width": float(width), "islands_to_rim": int(absorbed),
            "hull_area_share": share, "side_margin": margin,
            "ambiguous": bool(margin < SIDE_MARGIN),
            "n_fetal": int((labels == FETAL).sum()),
            "n_maternal": int((labels == MATERNAL).sum()), "n_rim": int((labels == RIM).sum())}
    if info["n_fetal"] == 0 or info["n_maternal"] == 0:
        raise ValueError("side labelling found no fetal or no maternal vertices outside "
                         f"the rim (rim width {width:.3g} mm is too wide for this mesh)")
    return labels, info


def swap_sides(labels):
    """Labels with fetal and maternal exchanged (rim and interior kept): the placenta
    turned over, for a side choice the user has found wrong."""
    labels = np.asarray(labels)
    out = labels.copy()
    out[labels == FETAL] = MATERNAL
    out[labels == MATERNAL] = FETAL
    return out


def absorb_small_islands(adj, rim, side, areas, share):
    """Move small disconnected pieces of either side into the rim.

    Parameters
    ----------
    adj : (B, B) sparse boundary adjacency.
    rim : (B,) bool, the current rim.
    side : (B,) bool, one cluster (its complement is the other).
    areas : (B,) boundary vertex areas.
    share : a piece whose area is below ``share`` times its side's largest piece is moved.

    Returns
    -------
    rim : (B,) bool, the rim with the small pieces added; n_moved : vertices moved.
    """
    rim = rim.copy()
    moved = 0
    for s in (side, ~side):
        keep = np.flatnonzero(s & ~rim)
        if len(keep) == 0:
            continue
        n, comp = csgraph.connected_components(adj[keep][:, keep], directed=False)
        if n < 2:
            continue
        piece_area = np.bincount(comp, weights=areas[keep], minlength=n)
        small = piece_area < share * piece_area.max()
        lost = keep[small[comp]]
        rim[lost] = True
        moved += len(lost)
    return rim, moved


def _sides_connected(adj, rim, maternal) -> bool:
    """True if each side, rim removed, is one connected piece."""
    for side in (maternal, ~maternal):
        keep = np.flatnonzero(side & ~rim)
        if len(keep) == 0:
            return False
        n, _ = csgraph.connected_components(adj[keep][:, keep], directed=False)
        if n > 1:
            return False
    return True
