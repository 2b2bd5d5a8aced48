"""Fetal / maternal / rim labelling of the boundary by spectral clustering (Sec. 2.2).

Affinity ``w_ij = exp(gamma * n_i . n_j)`` between boundary vertices at most ``ring``
edges apart, the normalised Laplacian ``L = I - D^-1/2 W D^-1/2``, and the sign of its
second eigenvector (ARPACK; on a large boundary, LOBPCG with a multigrid preconditioner to
the same residual, see :func:`spectral_vectors`).  The cluster with more boundary area on
its convex hull is maternal (the uterine side is the convex one; the paper counts hull
vertices).  The rim starts
as the vertices with a neighbour in the other cluster and is dilated to a geodesic width
along the boundary; stray pieces of a side beyond it join it, and it is widened until
neither side falls apart into larger pieces, but never past :data:`MAX_RIM_SHARE` of the
boundary area: then each side keeps its largest piece and the rest joins the rim.  A
split is only accepted when both parts are large (:data:`MIN_SIDE_SHARE`), so a spur, an
island or a patch by the rim can never be a side.  :func:`image_side_evidence` checks the
choice against the image (amniotic fluid outside the fetal side).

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

from .errors import SideLabelError
from .precondition import symmetric_vcycle
from .mesh import TetMesh
from .template import FETAL, INTERIOR, MATERNAL, RIM

__all__ = ["boundary_adjacency", "spectral_bipartition", "spectral_vectors", "smooth_normals",
           "label_sides", "swap_sides", "absorb_small_islands", "keep_largest_pieces",
           "image_side_evidence", "SIDE_MARGIN", "ISLAND_SHARE", "MIN_SIDE_SHARE",
           "MAX_RIM_SHARE", "NARROW_RIM_SHARE", "EVIDENCE_CONTRAST", "MULTILEVEL_MIN_VERTS",
           "SPECTRAL_TOL"]

# Below this difference of hull-area shares (maternal minus fetal, out of 1) the choice of
# the maternal side is flagged as ambiguous.  Phantom caps, wraps and folds scored 0.76-1.0,
# a flat disc 0.0.
SIDE_MARGIN = 0.2

# Pieces of a side (rim removed) with less than this share of the side's largest piece's
# area are stray vertices, not a second lobe: they join the rim.
ISLAND_SHARE = 0.05

# Each part of an accepted split must hold this share of the boundary area in one piece
# (measured: the true split of every phantom family, seeds 0-2, 0.45-0.50; a 17-vertex
# spur split off by the raw normals is far under 0.01).
MIN_SIDE_SHARE = 0.2

# The rim may be widened (to reconnect a side) only while it stays under this share of the
# boundary area; a rim that starts above it is not widened at all.  Half-size phantoms
# with a 3-voxel rim start at 0.25-0.64 (the side wall alone is ~0.2 of their boundary).
MAX_RIM_SHARE = 0.3

# A rim band that would hold more than this share of the boundary area (outside the
# field-of-view cut) is narrowed to hold just this share: on a small or thin placenta a
# width fixed in voxels would otherwise swallow a side.  Half-size phantoms with the
# 5-voxel rim hold 0.43-0.65 (family medians), bilobed ones 0.82-0.91 with 3-4 % left
# for the fetal side.
NARROW_RIM_SHARE = 0.7

# Eigenvectors tried for the split, in order (the 2nd, 3rd and 4th).
SPLIT_CANDIDATES = 3

# From this many boundary vertices on, the split's eigenvectors come from the multilevel
# solver (_multilevel_vectors) instead of ARPACK, whose Lanczos steps grow with the mesh
# (the low eigenvalues are ~1e-4 apart: 1,196 matvecs at 21k boundary vertices, 2,600 at
# 55k).  Below it the labels are ARPACK's, bitwise.
MULTILEVEL_MIN_VERTS = 20_000

# Residual at which both eigenvector paths stop: ||S y - mu y|| / ||y|| of the normalised
# affinity S (ARPACK's tol relative to mu ~ 1).  Only the sign pattern is used: 1e-6 gave
# the labels of 1e-10 on a 289k-tet mesh, 1e-5 moved 0.04 % of them.
SPECTRAL_TOL = 1e-6

# Two ring-1 neighbours are aggregated together only while their normal affinity
# exp(gamma (n.n - 1)) is at least this share of the larger one around them (0.25: ~25 deg
# at gamma 20), so that no aggregate crosses a sharp edge between the sides.
AGGREGATE_AFFINITY = 0.25

# The multilevel hierarchy stops at this many rows (solved dense) or when a level no longer
# shrinks by a third; LOBPCG gives up (and ARPACK takes over) after this many iterations.
MULTILEVEL_COARSEST = 400
MULTILEVEL_MAXITER = 40

# Normal smoothing iterations at most (the diffusion reaches edge * sqrt(iterations)).
SMOOTH_MAX_ITER = 64

# |normalised contrast| of the image outside fetal vs maternal faces below which the
# image says nothing about the sides (see image_side_evidence).  Measured on the 4D
# phantoms (noise 0.1-0.15, 3 frames): 0.44-0.46 with fluid and wall around the organ,
# at most 0.012 without.
EVIDENCE_CONTRAST = 0.1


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


def _affinity(normals, adjacency, gamma, ring) -> sp.csr_matrix:
    """(M, M) symmetric normal affinity ``W`` over ``ring``-edge neighbourhoods (zero
    diagonal)."""
    m = len(normals)
    step = (adjacency != 0).astype(np.float64) + sp.identity(m, format="csr")
    reach = step.copy()
    for _ in range(ring - 1):
        reach = (reach @ step).astype(bool).astype(np.float64)
    reach = sp.triu(reach, k=1).tocoo()
    # exp(gamma (n.n - 1)): the constant factor exp(-gamma) cancels in the normalisation.
    w = np.exp(gamma * (np.einsum("ij,ij->i", normals[reach.row], normals[reach.col]) - 1.0))
    wmat = sp.coo_matrix((w, (reach.row, reach.col)), shape=(m, m)).tocsr()
    return wmat + wmat.T


def _normalised_affinity(normals, adjacency, gamma, ring):
    """``S = D^-1/2 W D^-1/2`` of the normal affinity over ``ring``-edge neighbourhoods,
    with ``D^-1/2`` (M,) and the unit top eigenvector ``sqrt(d)`` (M,) of S."""
    wmat = _affinity(normals, adjacency, gamma, ring)
    d = np.asarray(wmat.sum(axis=1)).ravel()
    dinv = 1.0 / np.sqrt(np.maximum(d, 1e-300))
    s = sp.diags(dinv) @ wmat @ sp.diags(dinv)
    u = np.sqrt(np.maximum(d, 0.0))
    u /= np.linalg.norm(u)
    return s, dinv, u


def spectral_vectors(normals: np.ndarray, adjacency: sp.csr_matrix, gamma: float = 20.0,
                     ring: int = 3, k: int = 1):
    """The 2nd to (k+1)-th eigenvectors of the normalised Laplacian (random-walk form).

    Parameters
    ----------
    normals : (M, 3) unit normals.
    adjacency : (M, M) boundary edge graph.
    gamma : affinity sharpness.
    ring : neighbourhood size in edges.
    k : how many non-trivial eigenvectors.

    Returns
    -------
    (M, k) float, columns in increasing order of the Laplacian's eigenvalue.

    From :data:`MULTILEVEL_MIN_VERTS` vertices on the vectors come from
    :func:`_multilevel_vectors` (the same eigenvectors to the same residual, in a few
    preconditioned iterations instead of thousands of Lanczos steps); below it, and
    wherever that path does not reach the residual, from ARPACK as here.
    """
    m = len(normals)
    if m >= MULTILEVEL_MIN_VERTS and m > 8 * (k + 1):
        vecs = _multilevel_vectors(normals, adjacency, gamma, ring, k)
        if vecs is not None:
            return vecs
    s, dinv, u = _normalised_affinity(normals, adjacency, gamma, ring)
    # The largest eigenvalue of S (the smallest of L = I - S) is 1, with eigenvector
    # sqrt(d).  Deflate it and take the top of what is left: the 2nd eigenvector of L.
    # Asking ARPACK for the top two of S instead misses the 2nd when it lies within ~tol
    # of 1, i.e. exactly when the two sides are nearly disconnected (a sharp-edged slab:
    # 1 - 1.1e-5, returned the 3rd eigenvector, which splits the side wall off).
    deflated = spla.LinearOperator((m, m), matvec=lambda x: s @ x - u * (u @ x),
                                   dtype=np.float64)
    v0 = np.cos(np.arange(m) * 0.7) + 1.5         # deterministic start vector
    v0 -= u * (u @ v0)
    # tol 1e-6: only the sign pattern is used; identical labels to 1e-10 on a 289k-tet
    # mesh, 2.5x faster (1e-5 already moved 0.04% of the labels).
    vals, vecs = spla.eigsh(deflated, k=k + 1, which="LA", v0=v0,
                            tol=1e-6, maxiter=20 * m)
    order = np.argsort(-vals)[:k]
    return vecs[:, order] * dinv[:, None]


def _multilevel_vectors(normals, adjacency, gamma, ring, k):
    """The 2nd to (k+1)-th eigenvectors of :func:`spectral_vectors` by LOBPCG with a
    multigrid preconditioner, or None where they do not reach :data:`SPECTRAL_TOL`.

    The generalised problem ``(D - W) x = lambda D x`` (the random-walk form, the same
    vectors as ARPACK's on ``S`` times ``D^-1/2``) with the constants as constraint.
    Aggregates of ring-1 neighbours with similar normals (:data:`AGGREGATE_AFFINITY`),
    aggregated again level by level, give both the start (the coarsest problem solved
    dense, prolonged level by level with two smoothing steps and a Rayleigh-Ritz step
    each) and the preconditioner (a symmetric V-cycle of smoothed aggregation on
    ``D - W + 1e-6 D``, one Gauss-Seidel sweep each way, the coarsest level exact).
    Deterministic: no random start, no randomised estimate.

    Parameters
    ----------
    normals : (M, 3) unit normals.
    adjacency : (M, M) boundary edge graph.
    gamma, ring : affinity sharpness and neighbourhood size in edges.
    k : how many non-trivial eigenvectors.

    Returns
    -------
    (M, k) float, columns in increasing order of the eigenvalue, or None.
    """
    import warnings

    from scipy.linalg import cho_factor, cho_solve, eigh

    w = _affinity(normals, adjacency, gamma, ring)
    m = w.shape[0]
    d = np.asarray(w.sum(axis=1)).ravel()
    if not np.all(d > 0):
        return None                              # an isolated vertex: ARPACK copes
    a = (sp.diags(d) - w).tocsr()
    # Aggregates: 0/1 maps from each level to the next.
    coo = adjacency.tocoo()
    w1 = np.exp(gamma * (np.einsum("ij,ij->i", normals[coo.row], normals[coo.col]) - 1.0))
    graph = _strong(sp.csr_matrix((w1, (coo.row, coo.col)), shape=(m, m)))
    maps = []
    while graph.shape[0] > MULTILEVEL_COARSEST:
        t = _aggregate(graph)
        if t.shape[1] > (2 * t.shape[0]) // 3:
            break
        maps.append(t)
        graph = _strong((t.T @ graph @ t).tocsr())
    if not maps:
        return None
    # Start: the piecewise-constant Galerkin problems, coarsest first.
    ws = [w]
    for t in maps:
        ws.append((t.T @ ws[-1] @ t).tocsr())
    dc = np.asarray(ws[-1].sum(axis=1)).ravel()
    block = min(2 * (k + 1) + 1, len(dc))
    _, y = eigh((sp.diags(dc) - ws[-1]).toarray(), np.diag(dc), subset_by_index=[0, block - 1])
    for t, wl in zip(reversed(maps), reversed(ws[:-1])):
        dl = np.asarray(wl.sum(axis=1)).ravel()
        x = t @ y
        for _ in range(2):
            x = 0.5 * (x + (wl @ x) / dl[:, None])
        ar = x.T @ (dl[:, None] * x - wl @ x)
        br = x.T @ (dl[:, None] * x)
        _, c = eigh(0.5 * (ar + ar.T), 0.5 * (br + br.T))
        y = x @ c
    # Preconditioner: smoothed prolongations (Jacobi, Gershgorin weight), Galerkin levels.
    levels = []
    al = (a + sp.diags(1e-6 * d)).tocsr()
    for t in maps:
        scale = (4.0 / 3.0) / np.asarray(abs(al).sum(axis=1)).ravel()
        p = (t - sp.diags(scale) @ (al @ t)).tocsr()
        r = p.T.tocsr()
        al.sort_indices()
        levels.append((al, p, r))
        al = (r @ al @ p).tocsr()
    coarse = cho_factor(al.toarray(), lower=True)

    def vcycle(b):
        return symmetric_vcycle(levels, lambda r: cho_solve(coarse, r), b)

    # LOBPCG on L = I - S (y = sqrt(d) x), where scipy's stopping test on ||L y - lambda y||
    # for unit y is the residual of SPECTRAL_TOL; the V-cycle for D - W + 1e-6 D, scaled,
    # preconditions L + 1e-6 I.
    root = np.sqrt(d)
    scaled = sp.diags(1.0 / root) @ w @ sp.diags(1.0 / root)
    lap = (sp.identity(m, format="csr") - scaled).tocsr()

    def prec(b):
        b = np.asarray(b, dtype=np.float64)
        flat = b.ndim == 1
        b = b.reshape(m, -1)
        out = root[:, None] * vcycle(root[:, None] * b)
        return out[:, 0] if flat else out

    op = spla.LinearOperator((m, m), matvec=prec, matmat=prec, dtype=np.float64)
    u = (root / np.linalg.norm(root))[:, None]
    start = root[:, None] * y[:, 1:k + 2]
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")         # not converged: checked below
            vals, vecs = spla.lobpcg(lap, np.ascontiguousarray(start), M=op, Y=u,
                                     largest=False, tol=SPECTRAL_TOL,
                                     maxiter=MULTILEVEL_MAXITER)
    except np.linalg.LinAlgError:                   # a degenerate basis: ARPACK instead
        return None
    order = np.argsort(vals, kind="stable")[:k]
    vals, vecs = vals[order], vecs[:, order]
    res = np.linalg.norm(lap @ vecs - vecs * vals, axis=0)
    if not np.all(res <= SPECTRAL_TOL * np.linalg.norm(vecs, axis=0)):
        return None
    return vecs / root[:, None]


def _strong(graph):
    """``graph`` (zero diagonal) without the entries under :data:`AGGREGATE_AFFINITY`
    times the smaller of its two ends' largest entry."""
    graph = sp.csr_matrix(graph)
    graph.setdiag(0)
    graph.eliminate_zeros()
    top = np.asarray(graph.max(axis=1).todense()).ravel()
    coo = graph.tocoo()
    keep = coo.data >= AGGREGATE_AFFINITY * np.minimum(top[coo.row], top[coo.col])
    return sp.csr_matrix((coo.data[keep], (coo.row[keep], coo.col[keep])),
                         shape=graph.shape)


def _aggregate(graph):
    """(n, n_aggregates) 0/1 map of pyamg's standard aggregation of ``graph``; vertices it
    leaves out become aggregates of their own."""
    from pyamg.aggregation import standard_aggregation
    agg = standard_aggregation(sp.csr_array(graph))[0].tocoo()
    n = graph.shape[0]
    col = np.full(n, -1, np.int64)
    col[agg.row] = agg.col
    lone = np.flatnonzero(col < 0)
    col[lone] = agg.shape[1] + np.arange(len(lone))
    return sp.csr_matrix((np.ones(n), (np.arange(n), col)),
                         shape=(n, agg.shape[1] + len(lone)))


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
    return spectral_vectors(normals, adjacency, gamma, ring, k=1)[:, 0] > 0


def smooth_normals(normals: np.ndarray, adjacency: sp.csr_matrix, areas: np.ndarray,
                   iterations: int) -> np.ndarray:
    """(M, 3) unit normals diffused ``iterations`` times over the 1-ring (area weighted).

    Diffusion reaches about ``edge * sqrt(iterations)``: features narrower than that
    (a finger two voxels thick, boundary speckle, a staircase) lose their own normals and
    take those of the surface they stick out of.
    """
    step = ((adjacency != 0).astype(np.float64) + sp.identity(len(normals), format="csr")) \
        @ sp.diags(areas)
    out = normals.copy()
    for _ in range(iterations):
        out = step @ out
        out /= np.maximum(np.linalg.norm(out, axis=1, keepdims=True), 1e-300)
    return out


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
                max_widen: int = 6, hull_tol: float | None = None, forced_rim=None):
    """Vertex labels 0 interior, 1 fetal, 2 maternal, 3 rim.

    The boundary is split in two by the spectral clustering of its normals, taking the
    first of the 2nd to 4th eigenvectors whose two parts each hold at least
    :data:`MIN_SIDE_SHARE` of the boundary area in one connected piece, else the same on
    normals smoothed over about half a rim width (:func:`smooth_normals`), else the split
    by the normals' sign along the thinnest principal axis.  The rim starts at ``rim_width``
    (narrowed where that band would hold more than :data:`NARROW_RIM_SHARE` of the
    boundary area) and is widened (by half its start width, at
    most ``max_widen`` times, and never beyond :data:`MAX_RIM_SHARE` of the boundary area
    when it starts below that) until each side is in one piece; if a side is still in
    several, its largest piece is kept and the others join the rim.

    Parameters
    ----------
    mesh : the rest mesh.
    rim_width : geodesic half width of the rim along the boundary (mm), e.g. 5 voxels.
    gamma, ring : spectral clustering parameters.
    max_widen : how many times the rim may grow by half its start width to keep each side in
        one piece.
    hull_tol : distance (mm) within which boundary area counts as on the convex hull
        (default ``rim_width / 5``, one voxel for the default rim).
    forced_rim : (N,) bool over the mesh's vertices that are rim whatever the split says
        (the faces cut by the field of view); they also take no part in the side vote.

    Returns
    -------
    labels : (N,) int64.
    info : dict with ``rim_width`` used, cluster sizes (``n_fetal``, ``n_maternal``,
        ``n_rim``), ``islands_to_rim`` (vertices of small pieces moved),
        ``hull_area_share`` (maternal, fetal), ``side_margin`` (their difference),
        ``ambiguous`` (margin below :data:`SIDE_MARGIN`),
        and the safeguards: ``split`` (which eigenvector split the boundary: 2-4, 12-14
        on smoothed normals, -1 for the principal-axis split), ``split_share`` (the smaller part's largest piece,
        share of the boundary area), ``side_area_share`` (maternal, fetal: share of the
        boundary area), ``rim_share``, ``rim_cap_hit`` (the widening stopped at
        :data:`MAX_RIM_SHARE` or ``max_widen`` with a side still in pieces),
        ``pieces_to_rim`` / ``verts_to_rim`` (pieces and vertices of a side moved to the
        rim to keep its largest piece).
    """
    faces = mesh.boundary_faces
    bv = np.unique(faces)
    local = np.full(mesh.n_verts, -1)
    local[bv] = np.arange(len(bv))
    lf = local[faces]
    adj = boundary_adjacency(lf, len(bv))
    lengths = boundary_adjacency(lf, len(bv), mesh.verts[bv])
    areas = mesh.boundary_vertex_areas()[bv]
    total = float(areas.sum())
    edge = float(lengths.data.mean())
    iters = int(min(SMOOTH_MAX_ITER, np.ceil((0.5 * rim_width / edge) ** 2)))
    normals = mesh.boundary_vertex_normals()[bv]
    cluster, split, split_share = _robust_split(mesh.verts[bv], normals, adj, areas,
                                                gamma, ring)
    if split_share < MIN_SIDE_SHARE:
        # Smoothing blurs the sides' contrast across a thin rim (it cost a 4 mm-slice
        # saddle 37 % accuracy), so only when the raw normals gave no valid split.
        smoothed = smooth_normals(normals, adj, areas, iters)
        alt = _robust_split(mesh.verts[bv], smoothed, adj, areas, gamma, ring)
        if alt[2] > split_share:
            cluster, split, split_share = alt[0], alt[1] + (10 if alt[1] > 0 else 0), alt[2]
    maternal = cluster
    # Rim seeds: vertices with a neighbour in the other cluster.
    coo = adj.tocoo()
    cross = maternal[coo.row] != maternal[coo.col]
    seeds = np.unique(coo.row[cross])
    dist = (csgraph.dijkstra(lengths, directed=False, indices=seeds, min_only=True)
            if len(seeds) else np.full(len(bv), np.inf))
    forced = (np.zeros(len(bv), bool) if forced_rim is None
              else np.asarray(forced_rim, bool)[bv])
    width, narrowed = _rim_width_for(rim_width, dist, forced, areas, edge)
    step = 0.5 * width
    rim, absorbed = absorb_small_islands(adj, (dist <= width) | forced, maternal, areas,
                                         ISLAND_SHARE)
    base_share = float(areas[rim].sum()) / total
    cap_hit = False
    for _ in range(max_widen):
        if _sides_connected(adj, rim, maternal) or rim.all():
            break
        wider, moved = absorb_small_islands(adj, (dist <= width + step) | forced,
                                            maternal, areas, ISLAND_SHARE)
        # The widening may not take a rim that started thin beyond the cap: a bilobed
        # placenta's lobes are not to be joined by eating its sides.
        if float(areas[wider].sum()) / total > max(MAX_RIM_SHARE, base_share):
            cap_hit = True
            break
        rim, absorbed, width = wider, moved, width + step
    else:
        cap_hit = not _sides_connected(adj, rim, maternal)
    rim, pieces, verts_moved = keep_largest_pieces(adj, rim, maternal, areas)
    # The maternal side is the convex one (on the uterine wall): the cluster with more
    # boundary area on the convex hull, rim excluded.  Area within a tolerance of the hull
    # surface rather than a count of hull vertices: on a cylinder-like side qhull keeps
    # only the ends of the rulings, next to the rim, and the count becomes a coin toss.
    tol = hull_tol if hull_tol is not None else rim_width / 5.0
    near = hull_distance(mesh.verts[bv], merge=0.2 * tol) <= tol
    score = [float((areas * (near & ~rim & side)).sum()) for side in (cluster, ~cluster)]
    hull_share = [x / max(sum(score), 1e-300) for x in score]
    maternal = cluster if score[0] >= score[1] else ~cluster
    share = hull_share if maternal is cluster else hull_share[::-1]
    labels = np.full(mesh.n_verts, INTERIOR, np.int64)
    labels[bv] = np.where(rim, RIM, np.where(maternal, MATERNAL, FETAL))
    margin = float(share[0] - share[1])
    info = {"rim_width": float(width), "rim_narrowed": bool(narrowed),
            "islands_to_rim": int(absorbed),
            "hull_area_share": [float(x) for x in share], "side_margin": margin,
            "ambiguous": bool(margin < SIDE_MARGIN),
            "n_fetal": int((labels == FETAL).sum()),
            "n_maternal": int((labels == MATERNAL).sum()), "n_rim": int((labels == RIM).sum()),
            "split": int(split), "split_share": float(split_share),
            "side_area_share": [float(areas[~rim & maternal].sum() / total),
                                float(areas[~rim & ~maternal].sum() / total)],
            "rim_share": float(areas[rim].sum() / total), "rim_cap_hit": bool(cap_hit),
            "pieces_to_rim": int(pieces), "verts_to_rim": int(verts_moved),
            "forced_rim": int(forced.sum())}
    if info["n_fetal"] == 0 or info["n_maternal"] == 0:
        cut = float(areas[forced].sum()) / total
        raise SideLabelError(
            "side labelling found no fetal or no maternal surface outside the rim "
            f"(rim {info['rim_share']:.0%} of the boundary, {cut:.0%} of it cut by the "
            f"field of view, rim width {width:.3g} mm): the placenta is too small, too "
            "thin or too much of it lies outside the field of view to tell its sides",
            cut_share=cut)
    return labels, info


def _rim_width_for(rim_width, dist, forced, areas, edge):
    """The rim half width to use, and whether it was narrowed.

    ``rim_width`` unless the band it gives would hold more than :data:`NARROW_RIM_SHARE`
    of the boundary area outside the ``forced`` rim, as on a small or thin placenta
    where a fixed width in voxels swallows the sides; then the width whose band holds
    :data:`NARROW_RIM_SHARE` of it (the area-weighted quantile of the distance to the split),
    but never under one mean boundary edge.
    """
    free = ~forced & np.isfinite(dist)
    total = float(areas[~forced].sum())
    if float(areas[free & (dist <= rim_width)].sum()) <= NARROW_RIM_SHARE * total:
        return float(rim_width), False
    order = np.argsort(dist[free], kind="stable")
    cdf = np.cumsum(areas[free][order]) / total
    k = min(int(np.searchsorted(cdf, NARROW_RIM_SHARE)), len(order) - 1)
    return float(max(dist[free][order][k], edge)), True


def _robust_split(points, normals, adj, areas, gamma, ring):
    """The side bipartition that passes :data:`MIN_SIDE_SHARE`.

    Returns ``(cluster (B,) bool, which, share)``: ``which`` is the eigenvector (2-4) or
    -1 (thinnest-axis split, used when no eigenvector passes), ``share`` the smaller
    part's largest connected piece as a share of the boundary area.
    """
    vecs = spectral_vectors(normals, adj, gamma, ring, k=SPLIT_CANDIDATES)
    best = None
    for j in range(vecs.shape[1]):
        cand = vecs[:, j] > 0
        share = _split_share(adj, cand, areas)
        if share >= MIN_SIDE_SHARE:
            return cand, j + 2, share
        if best is None or share > best[2]:
            best = (cand, j + 2, share)
    # Thinnest principal axis of the boundary points: the normals of the two sides point
    # either way along it on any placenta that does not wrap past a half turn.
    c = points - np.average(points, axis=0, weights=areas)
    _, vec = np.linalg.eigh((c * areas[:, None]).T @ c)
    cand = normals @ vec[:, 0] > 0
    share = _split_share(adj, cand, areas)
    return (cand, -1, share) if share > best[2] else best


def _split_share(adj, cluster, areas) -> float:
    """Area share of the smaller of the two clusters' largest connected pieces."""
    out = []
    for side in (cluster, ~cluster):
        keep = np.flatnonzero(side)
        if len(keep) == 0:
            return 0.0
        n, comp = csgraph.connected_components(adj[keep][:, keep], directed=False)
        out.append(np.bincount(comp, weights=areas[keep], minlength=n).max())
    return float(min(out) / areas.sum())


def keep_largest_pieces(adj, rim, side, areas):
    """Move every piece of either side but its largest (by area) into the rim.

    Parameters
    ----------
    adj : (B, B) sparse boundary adjacency.
    rim : (B,) bool, the current rim.
    side : (B,) bool, one cluster (its complement is the other).
    areas : (B,) boundary vertex areas.

    Returns
    -------
    rim : (B,) bool; n_pieces : pieces moved; n_verts : vertices moved.
    """
    rim = rim.copy()
    pieces = moved = 0
    for keep, comp, piece_area in list(_split_pieces(adj, rim, side, areas)):
        lost = keep[comp != np.argmax(piece_area)]
        rim[lost] = True
        pieces += len(piece_area) - 1
        moved += len(lost)
    return rim, pieces, moved


def _split_pieces(adj, rim, side, areas):
    """For each side (``side`` and its complement) that the rim cuts into several pieces:
    ``(keep, comp, piece_area)``, its vertices, their piece index and the pieces' areas."""
    for s in (side, ~side):
        keep = np.flatnonzero(s & ~rim)
        if len(keep) == 0:
            continue
        n, comp = csgraph.connected_components(adj[keep][:, keep], directed=False)
        if n >= 2:
            yield keep, comp, np.bincount(comp, weights=areas[keep], minlength=n)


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
    for keep, comp, piece_area in list(_split_pieces(adj, rim, side, areas)):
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


def image_side_evidence(verts, boundary_faces, labels, image, affine, voxel_size,
                        depths=(1.5, 2.5)) -> dict:
    """What the image says about the side labels: amniotic fluid (bright on T2 / BOLD)
    should lie outside the fetal side, the uterine wall (darker) outside the maternal.

    The image is sampled (trilinear, through ``affine``) at the centroids of the fetal and
    of the maternal boundary faces moved ``depths`` voxels along the outward face normals.

    Parameters
    ----------
    verts : (N, 3) vertex positions (world mm).
    boundary_faces : (F, 3) outward-wound boundary faces.
    labels : (N,) vertex labels (1 fetal, 2 maternal, 3 rim, 0 interior); a face belongs
        to a side when all three of its vertices do.
    image : (X, Y, Z) or (X, Y, Z, T) array; 4D images are averaged over time.
    affine : (4, 4) voxel-to-world matrix of ``image``.
    voxel_size : mm per voxel step along the normal.
    depths : sampling distances in voxels (past the partial-volume voxel at the boundary).

    Returns
    -------
    dict with ``fetal_median``, ``maternal_median`` (intensities), ``contrast``
    ``(fetal - maternal) / (|fetal| + |maternal|)`` in [-1, 1], ``agrees`` (True: fetal
    outside brighter by at least :data:`EVIDENCE_CONTRAST`, False: darker by that,
    None: too little contrast or no samples), ``n_fetal`` / ``n_maternal`` samples.
    """
    from scipy import ndimage

    from .mesh import triangle_areas_normals
    verts = np.asarray(verts, float)
    faces = np.asarray(boundary_faces)
    labels = np.asarray(labels)
    img = np.asarray(image, float)
    if img.ndim == 4:
        img = img.mean(axis=3)
    _, fn = triangle_areas_normals(verts, faces)
    cent = verts[faces].mean(axis=1)
    inv = np.linalg.inv(np.asarray(affine, float))
    out = {}
    for name, lab in (("fetal", FETAL), ("maternal", MATERNAL)):
        sel = (labels[faces] == lab).all(axis=1)
        pts = np.concatenate([cent[sel] + d * voxel_size * fn[sel] for d in depths])
        ijk = pts @ inv[:3, :3].T + inv[:3, 3]
        vals = ndimage.map_coordinates(img, ijk.T, order=1, mode="nearest")
        out[f"n_{name}"] = int(len(vals))
        out[f"{name}_median"] = float(np.median(vals)) if len(vals) else float("nan")
    f, m = out["fetal_median"], out["maternal_median"]
    contrast = (f - m) / max(abs(f) + abs(m), 1e-12) if np.isfinite(f + m) else float("nan")
    out["contrast"] = float(contrast)
    out["agrees"] = (None if not np.isfinite(contrast) or abs(contrast) < EVIDENCE_CONTRAST
                     else bool(contrast > 0))
    return out
