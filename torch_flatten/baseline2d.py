"""The 2D baseline of Section 3 (Miao et al. 2017), emulated as the paper does.

Miao et al. parameterise nested 2D surfaces spanning the placenta, each independently,
to a disc.  The paper derives such surfaces from its own volumetric map: the flattened
volume is cut by planes one voxel apart (``z = const``), each cut pulled back to the
original space (barycentric coordinates), harmonically parameterised to the unit disc with
a fixed boundary (a corresponding point on the north pole), then areas and edge lengths
in the disc are scaled to zero mean log-distortion.  The volumetric method's distortion on
the *same* triangles (flat plane vs original space) is the comparison.

Functions
---------
- :func:`slice_tet_mesh`: the cut of a tet mesh by ``z = c`` in flat space, as a
  conforming triangle mesh with its original-space positions.
- :func:`harmonic_disc_map`: fixed-boundary harmonic map (cotangent weights) to the disc.
- :func:`surface_distortion`: areal and metric log2 distortion of a triangle map.
- :func:`compare_2d_baseline`: the whole comparison for one flattened mesh.
"""
from __future__ import annotations

import numpy as np
import scipy.sparse as sp
import scipy.sparse.csgraph as csgraph
import scipy.sparse.linalg as spla

__all__ = ["slice_tet_mesh", "harmonic_disc_map", "surface_distortion",
           "compare_2d_baseline", "boundary_loop", "largest_component"]

_TET_EDGES = np.array([[0, 1], [0, 2], [0, 3], [1, 2], [1, 3], [2, 3]])


def slice_tet_mesh(flat, rest, tets, z):
    """Intersect a tet mesh with the plane ``flat_z = z`` (marching tets).

    Parameters
    ----------
    flat : (N, 3) flattened vertex positions (the plane lives here).
    rest : (N, 3) original-space positions of the same vertices.
    tets : (K, 4) int.
    z : plane height (same units as ``flat``); vertices exactly on the plane count as
        above it (choose ``z`` off the vertex heights to avoid slivers).

    Returns
    -------
    pts_flat : (P, 3) cut points in flat space (``z`` column equal to ``z``).
    pts_rest : (P, 3) the same points in original space (linear along each cut edge, i.e.
        the piecewise-linear map's preimage).
    tris : (T, 3) int triangles, wound counter-clockwise in flat ``(x, y)``.  Points are
        shared between neighbouring tets (one per cut mesh edge), so the cut is conforming.
    """
    flat = np.asarray(flat, float)
    rest = np.asarray(rest, float)
    tets = np.asarray(tets)
    s = flat[:, 2] - z
    below = s < 0
    nb = below[tets].sum(1)
    cut = (nb > 0) & (nb < 4)
    tc = tets[cut]
    if len(tc) == 0:
        return np.zeros((0, 3)), np.zeros((0, 3)), np.zeros((0, 3), np.int64)
    # Unique cut edges.
    e = np.sort(tc[:, _TET_EDGES].reshape(-1, 2), axis=1)
    crossing = below[e[:, 0]] != below[e[:, 1]]
    ue, inv = np.unique(e[crossing], axis=0, return_inverse=True)
    edge_id = np.full(len(e), -1)
    edge_id[np.flatnonzero(crossing)] = inv.reshape(-1)
    edge_id = edge_id.reshape(-1, 6)
    sa, sb = s[ue[:, 0]], s[ue[:, 1]]
    t = sa / (sa - sb)
    pts_flat = flat[ue[:, 0]] + t[:, None] * (flat[ue[:, 1]] - flat[ue[:, 0]])
    pts_flat[:, 2] = z
    pts_rest = rest[ue[:, 0]] + t[:, None] * (rest[ue[:, 1]] - rest[ue[:, 0]])
    tris = []
    bl = below[tc]
    nbc = bl.sum(1)
    # Lone vertex (1 below or 3 below): the three edges from it.
    for lone_below in (True, False):
        sel = np.flatnonzero(nbc == (1 if lone_below else 3))
        if len(sel) == 0:
            continue
        lone = np.argmax(bl[sel] == lone_below, axis=1)
        ids = []
        for j in range(4):
            pick = [k for k, (a, b) in enumerate(_TET_EDGES) if a == j or b == j]
            ids.append(edge_id[sel][:, pick])
        ids = np.stack(ids, 1)                      # (S, 4, 3)
        tris.append(ids[np.arange(len(sel)), lone])
    # Two below, two above: a quad a-c, a-d, b-d, b-c split in two triangles.
    sel = np.flatnonzero(nbc == 2)
    if len(sel):
        local = {(a, b): k for k, (a, b) in enumerate(_TET_EDGES)}
        blq = bl[sel]
        order = np.argsort(~blq, axis=1, kind="stable")   # the two below first
        a, b, c, d = order.T
        eid = edge_id[sel]

        def ed(p, q):
            lo, hi = np.minimum(p, q), np.maximum(p, q)
            k = np.array([[local.get((i, j), -1) for j in range(4)] for i in range(4)])[lo, hi]
            return eid[np.arange(len(sel)), k]

        ac, ad, bd, bc = ed(a, c), ed(a, d), ed(b, d), ed(b, c)
        tris.append(np.stack([ac, ad, bd], 1))
        tris.append(np.stack([ac, bd, bc], 1))
    tris = np.concatenate(tris).astype(np.int64)
    # Orient counter-clockwise in the plane (the map is injective: no overlaps).
    p = pts_flat[:, :2]
    area2 = _cross2(p[tris[:, 1]] - p[tris[:, 0]], p[tris[:, 2]] - p[tris[:, 0]])
    neg = area2 < 0
    tris[neg, 1], tris[neg, 2] = tris[neg, 2].copy(), tris[neg, 1].copy()
    tris = tris[np.abs(area2) > 1e-14 * max(np.abs(area2).max(), 1e-300)]
    return pts_flat, pts_rest, tris


def _cross2(a, b):
    return a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]


def largest_component(tris, n_points):
    """Triangles of the largest (edge-)connected component, points re-indexed.

    Returns ``(tris, keep)`` with ``keep`` the old indices of the kept points."""
    if len(tris) == 0:
        return tris, np.zeros(0, np.int64)
    r = np.concatenate([tris[:, 0], tris[:, 1], tris[:, 2]])
    c = np.concatenate([tris[:, 1], tris[:, 2], tris[:, 0]])
    g = sp.coo_matrix((np.ones(len(r)), (r, c)), shape=(n_points, n_points))
    _, comp = csgraph.connected_components(g, directed=False)
    tc = comp[tris[:, 0]]
    big = np.bincount(tc).argmax()
    tris = tris[tc == big]
    keep = np.unique(tris)
    remap = np.full(n_points, -1)
    remap[keep] = np.arange(len(keep))
    return remap[tris], keep


def boundary_loop(tris):
    """Ordered boundary loops of a consistently wound triangle mesh.

    Returns a list of (L,) vertex arrays, longest first (each in the winding direction).
    """
    he = np.concatenate([tris[:, [0, 1]], tris[:, [1, 2]], tris[:, [2, 0]]])
    key = {tuple(x) for x in he.tolist()}
    bd = [tuple(x) for x in he.tolist() if (x[1], x[0]) not in key]
    nxt = {}
    for a, b in bd:
        nxt.setdefault(a, []).append(b)
    loops, seen = [], set()
    for a, _ in bd:
        if a in seen:
            continue
        loop, cur = [a], a
        seen.add(a)
        while True:
            cand = [b for b in nxt.get(cur, []) if b not in seen or b == a]
            if not cand:
                break
            cur = cand[0]
            if cur == a:
                break
            loop.append(cur)
            seen.add(cur)
        loops.append(np.array(loop, np.int64))
    loops.sort(key=len, reverse=True)
    return loops


def _cotan_laplacian(pts, tris):
    """(P, P) symmetric cotangent weight matrix W (w_ij = (cot a + cot b) / 2)."""
    n = len(pts)
    rows, cols, vals = [], [], []
    for i, j, k in ((0, 1, 2), (1, 2, 0), (2, 0, 1)):
        # angle at k, opposite edge (i, j)
        u = pts[tris[:, i]] - pts[tris[:, k]]
        v = pts[tris[:, j]] - pts[tris[:, k]]
        cr = np.linalg.norm(np.cross(u, v), axis=1)
        cot = (u * v).sum(1) / np.maximum(cr, 1e-300)
        rows += [tris[:, i], tris[:, j]]
        cols += [tris[:, j], tris[:, i]]
        vals += [0.5 * cot, 0.5 * cot]
    return sp.coo_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                         shape=(n, n)).tocsr()


def harmonic_disc_map(pts, tris, loop, north_index=0):
    """Fixed-boundary harmonic map of a disc-topology surface to the unit disc.

    Parameters
    ----------
    pts : (P, 3) surface points (original space: the cotangent weights come from here).
    tris : (T, 3) triangles.
    loop : (L,) ordered boundary vertices (counter-clockwise in the intended disc).
    north_index : position in ``loop`` of the corresponding point mapped to (0, 1).

    Returns
    -------
    (P, 2) disc coordinates.  The boundary is placed by arc length (original space).
    """
    loop = np.roll(np.asarray(loop), -int(north_index))
    seg = np.linalg.norm(pts[np.roll(loop, -1)] - pts[loop], axis=1)
    arc = np.concatenate([[0.0], np.cumsum(seg)[:-1]]) / seg.sum()
    ang = np.pi / 2 + 2 * np.pi * arc
    uv = np.zeros((len(pts), 2))
    uv[loop] = np.stack([np.cos(ang), np.sin(ang)], 1)
    w = _cotan_laplacian(pts, tris)
    lap = sp.diags(np.asarray(w.sum(1)).ravel()) - w
    is_b = np.zeros(len(pts), bool)
    is_b[loop] = True
    inner = np.flatnonzero(~is_b)
    if len(inner):
        lii = lap[inner][:, inner].tocsc()
        rhs = -lap[inner][:, loop] @ uv[loop]
        solve = spla.factorized(lii)
        uv[inner, 0] = solve(rhs[:, 0])
        uv[inner, 1] = solve(rhs[:, 1])
    return uv


def _tri_areas(p, tris):
    a = p[tris[:, 1]] - p[tris[:, 0]]
    b = p[tris[:, 2]] - p[tris[:, 0]]
    if p.shape[1] == 2:
        return 0.5 * _cross2(a, b)
    return 0.5 * np.linalg.norm(np.cross(a, b), axis=1)


def surface_distortion(orig, mapped, tris, *, normalize=True):
    """Areal and metric log2 distortion of a triangle map ``orig -> mapped``.

    Parameters
    ----------
    orig : (P, 3) original positions.  mapped : (P, 2) or (P, 3) mapped positions.
    tris : (T, 3).
    normalize : scale the map so the (original-area weighted) mean log2 area ratio and
        mean log2 edge ratio are 0 (the paper's normalisation of the disc maps).

    Returns
    -------
    dict: ``areal`` and ``metric`` (weighted mean of |log2 ratio|), per-triangle
    ``log2_area`` (T,), per-edge ``log2_edge`` (E,), weights ``w_tri``, ``w_edge``,
    ``flipped`` (triangles with non-positive mapped signed area, 2D maps only),
    ``area`` (total original area).
    """
    a_o = _tri_areas(orig, tris)
    a_m = _tri_areas(mapped, tris)
    flipped = int((a_m <= 0).sum()) if mapped.shape[1] == 2 else 0
    with np.errstate(divide="ignore", invalid="ignore"):
        la = np.log2(np.abs(a_m) / a_o)
    e = np.concatenate([tris[:, [0, 1]], tris[:, [1, 2]], tris[:, [2, 0]]])
    we = np.repeat(a_o / 3.0, 3)  # each triangle's area shared by its three edges
    key = np.sort(e, axis=1)
    ue, inv = np.unique(key, axis=0, return_inverse=True)
    inv = inv.reshape(-1)
    w_edge = np.bincount(inv, we, len(ue))
    lo = np.linalg.norm(orig[ue[:, 1]] - orig[ue[:, 0]], axis=1)
    lm = np.linalg.norm(mapped[ue[:, 1]] - mapped[ue[:, 0]], axis=1)
    with np.errstate(divide="ignore", invalid="ignore"):
        le = np.log2(lm / lo)
    ok_t = np.isfinite(la)
    ok_e = np.isfinite(le)
    if normalize:
        la = la - np.average(la[ok_t], weights=a_o[ok_t])
        le = le - np.average(le[ok_e], weights=w_edge[ok_e])
    return {"areal": float(np.average(np.abs(la[ok_t]), weights=a_o[ok_t])),
            "metric": float(np.average(np.abs(le[ok_e]), weights=w_edge[ok_e])),
            "log2_area": la, "log2_edge": le, "w_tri": a_o, "w_edge": w_edge,
            "flipped": flipped, "area": float(a_o.sum())}


def compare_2d_baseline(flat, rest, tets, voxel_size, *, offset=0.0, min_tris=20,
                        keep_surfaces=False):
    """The paper's comparison of the volumetric map with the 2D disc baseline.

    Parameters
    ----------
    flat : (N, 3) flattened positions (template mm), rest : (N, 3) original positions.
    tets : (K, 4).
    voxel_size : plane spacing (mm), one voxel.
    offset : plane heights are ``offset + k * voxel_size`` inside the flat volume's z range.
    min_tris : cuts with fewer triangles (their largest component) are skipped.
    keep_surfaces : also return each surface's points / triangles / per-triangle values.

    Returns
    -------
    dict with, over all kept surfaces (original-area weighted):
    ``baseline_areal``, ``baseline_metric`` (disc maps, normalised to zero mean log),
    ``volumetric_areal``, ``volumetric_metric`` (the same triangles, flat vs original,
    with the same normalisation), ``volumetric_areal_raw``, ``volumetric_metric_raw``
    (unnormalised), ``n_surfaces``, ``n_skipped`` (cuts that are not a disc or too small),
    ``baseline_flipped`` (disc triangles inverted by the harmonic map), ``surfaces``.
    """
    flat = np.asarray(flat, float)
    rest = np.asarray(rest, float)
    zmin, zmax = flat[:, 2].min(), flat[:, 2].max()
    ks = np.arange(np.ceil((zmin - offset) / voxel_size), np.floor((zmax - offset) / voxel_size) + 1)
    # Nudge the planes off the vertex heights (fetal/maternal vertices sit near +-h).
    zs = offset + ks * voxel_size + 1e-6 * voxel_size
    zs = zs[(zs > zmin + 0.05 * voxel_size) & (zs < zmax - 0.05 * voxel_size)]
    acc = {k: [] for k in ("b_a", "b_m", "v_a", "v_m", "vr_a", "vr_m", "w")}
    n_skip, flips, surfaces = 0, 0, []
    for z in zs:
        pf, pr, tris = slice_tet_mesh(flat, rest, tets, z)
        tris, keep = largest_component(tris, len(pf))
        if len(tris) < min_tris:
            n_skip += 1
            continue
        pf, pr = pf[keep], pr[keep]
        loops = boundary_loop(tris)
        n_e = len(np.unique(np.sort(np.concatenate([tris[:, [0, 1]], tris[:, [1, 2]],
                                                     tris[:, [2, 0]]]), 1), axis=0))
        if len(loops) != 1 or len(pf) - n_e + len(tris) != 1:
            n_skip += 1          # not a disc (a hole or a pinch): the disc map is undefined
            continue
        loop = loops[0]
        north = int(np.argmax(pf[loop, 1]))   # corresponding point: most +y in the template
        uv = harmonic_disc_map(pr, tris, loop, north)
        b = surface_distortion(pr, uv, tris, normalize=True)
        v = surface_distortion(pr, pf[:, :2], tris, normalize=True)
        vr = surface_distortion(pr, pf[:, :2], tris, normalize=False)
        flips += b["flipped"]
        acc["b_a"].append(b["areal"]); acc["b_m"].append(b["metric"])
        acc["v_a"].append(v["areal"]); acc["v_m"].append(v["metric"])
        acc["vr_a"].append(vr["areal"]); acc["vr_m"].append(vr["metric"])
        acc["w"].append(b["area"])
        if keep_surfaces:
            surfaces.append({"z": float(z), "pts_flat": pf, "pts_rest": pr, "tris": tris,
                             "disc": uv, "baseline_log2_area": b["log2_area"],
                             "volumetric_log2_area": v["log2_area"]})
    w = np.asarray(acc["w"])
    avg = (lambda k: float(np.average(acc[k], weights=w))) if len(w) else (lambda k: float("nan"))
    return {"baseline_areal": avg("b_a"), "baseline_metric": avg("b_m"),
            "volumetric_areal": avg("v_a"), "volumetric_metric": avg("v_m"),
            "volumetric_areal_raw": avg("vr_a"), "volumetric_metric_raw": avg("vr_m"),
            "n_surfaces": int(len(w)), "n_skipped": int(n_skip),
            "baseline_flipped": int(flips), "surfaces": surfaces}
