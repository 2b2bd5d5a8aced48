"""Tetrahedral meshes: validation, orientation, boundary, areas and volumes.

A :class:`TetMesh` is the rest shape ``Z`` of the paper (the in-vivo placenta in world
mm).  Everything the solver needs from the rest shape (inverse edge matrices, normalised
volumes and boundary areas) is derived here once.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp
import scipy.sparse.csgraph as csgraph
import torch

from .errors import MeshError
from .mat3 import det3_parts, inv3_parts, stack3

__all__ = ["MeshError", "TetMesh", "tet_signed_volumes", "tet_corners", "boundary_faces",
           "triangle_areas_normals"]


# Faces opposite vertex 0..3, wound outward for a positively oriented tet.
_LOCAL_FACES = np.array([[1, 2, 3], [0, 3, 2], [0, 1, 3], [0, 2, 1]])


def tet_corners(x: np.ndarray, tets: np.ndarray) -> np.ndarray:
    """Corner coordinates of tets, coordinate-major (the layout of :mod:`.mat3`'s parts).

    Parameters
    ----------
    x : (N, 3) float array
    tets : (K, 4) int array

    Returns
    -------
    (3, 4, K) array, ``[c, i, k] = x[tets[k, i], c]``; ``out[:, 1:] - out[:, :1]`` are the
    (3, 3, K) edge matrices with columns ``x_i - x_0``.
    """
    x = np.asarray(x)
    idx = np.ascontiguousarray(np.asarray(tets).T)
    out = np.empty((3,) + idx.shape, x.dtype)
    for c in range(3):                 # one gather per coordinate: 2x faster than x[tets]
        np.take(np.ascontiguousarray(x[:, c]), idx, out=out[c])
    return out


def tet_signed_volumes(verts: np.ndarray, tets: np.ndarray) -> np.ndarray:
    """Signed volumes of tets.

    Parameters
    ----------
    verts : (N, 3) float array
    tets : (K, 4) int array

    Returns
    -------
    (K,) float array, ``det([v1-v0, v2-v0, v3-v0]) / 6``; positive for positively
    oriented tets.
    """
    if not len(tets):
        return np.zeros(0)
    c = tet_corners(verts, tets)
    return det3_parts(c[:, 1:] - c[:, :1]) / 6.0


def _face_keys(tets: np.ndarray):
    """One int64 key per local face of every tet (4K,), equal for the same vertex triple
    whatever its winding, and whether each face is wound as an even permutation of its
    ascending vertices (4K,) bool; in the order of ``tets[:, _LOCAL_FACES].reshape(-1, 3)``.

    A triple ``lo < mid < hi`` is packed as ``(lo * base + mid) * base + hi`` (base: the
    vertex count), computed on the columns of ``tets``; beyond 2^21 vertices, where that
    would overflow, the keys are the ranks of the triples among all of them.
    """
    n = int(tets.max()) + 1 if tets.size else 1
    col = [np.ascontiguousarray(tets[:, i]) for i in range(4)]
    tri = [[col[i] for i in face] for face in _LOCAL_FACES]
    lo = [np.minimum(np.minimum(a, b), c) for a, b, c in tri]
    hi = [np.maximum(np.maximum(a, b), c) for a, b, c in tri]
    mid = [a + b + c - x - y for (a, b, c), x, y in zip(tri, lo, hi)]
    # Even (a cyclic rotation of the ascending triple) exactly when two of the three
    # cyclic pairs ascend.
    even = np.stack([((a < b).view(np.int8) + (b < c).view(np.int8) + (c < a).view(np.int8))
                     == 2 for a, b, c in tri], axis=1).ravel()
    if n <= 1 << 21:
        key = np.stack([(x * n + m) * n + y for x, m, y in zip(lo, mid, hi)], axis=1).ravel()
    else:
        rows = np.stack([np.stack(v, axis=1).ravel() for v in (lo, mid, hi)], axis=1)
        _, key = np.unique(rows, axis=0, return_inverse=True)
        key = key.reshape(-1)
    return key, even


@dataclass(frozen=True)
class _FaceGroups:
    """Equal keys of the (F,) face keys of :func:`_face_keys`.

    Attributes
    ----------
    order : (F,) sort order of the keys, equal keys adjacent.
    start : (G,) position in ``order`` where each group of equal keys begins.
    counts : (G,) size of each group.
    count_of : (F,) size of the group of each face.
    """

    order: np.ndarray
    start: np.ndarray
    counts: np.ndarray
    count_of: np.ndarray


def _face_groups(key: np.ndarray) -> _FaceGroups:
    """Group the equal entries of (F,) int64 ``key``."""
    n = len(key)
    order = np.argsort(key)
    s = key[order]
    new = np.ones(n, bool)
    new[1:] = s[1:] != s[:-1]
    start = np.flatnonzero(new)
    counts = np.diff(np.append(start, n))
    count_of = np.empty(n, np.int64)
    count_of[order] = np.repeat(counts, counts)
    return _FaceGroups(order, start, counts, count_of)


def _faces_at(tets: np.ndarray, index: np.ndarray) -> np.ndarray:
    """(M, 3) local faces ``index`` (into the 4K faces of ``tets``, 4 per tet), outward."""
    return tets[index[:, None] // 4, _LOCAL_FACES[index % 4]]


def boundary_faces(tets: np.ndarray) -> np.ndarray:
    """Faces that belong to exactly one tet, wound so their normal points outwards.

    Parameters
    ----------
    tets : (K, 4) int array of positively oriented tets.

    Returns
    -------
    (F, 3) int array, in the order of the tets (and of their local faces).
    """
    tets = np.asarray(tets)
    if not len(tets):
        return np.zeros((0, 3), tets.dtype)
    key, _ = _face_keys(tets)
    return _faces_at(tets, np.flatnonzero(_face_groups(key).count_of == 1))


def _check_faces(tets: np.ndarray) -> np.ndarray:
    """Check that the positively oriented ``tets`` fit together; return the boundary faces.

    In a consistently oriented manifold mesh every interior face is shared by exactly two
    tets, one on each side, and so is traversed in opposite directions by their outward
    windings.  A face wound the same way by both tets has both on the same side of it
    (the mesh folds over itself there) although each tet alone is positive.
    """
    key, even = _face_keys(tets)
    groups = _face_groups(key)
    over = groups.count_of > 2
    if over.any():
        n = int((groups.counts > 2).sum())
        tet_of = np.flatnonzero(over) // 4
        raise MeshError(f"{n} faces are shared by more than two tets (a non-manifold mesh; "
                        f"first tets: {np.unique(tet_of)[:10].tolist()})")
    pair = groups.start[groups.counts == 2]
    if len(pair):
        a, b = groups.order[pair], groups.order[pair + 1]   # the two sides of each face
        same = even[a] == even[b]
        if same.any():
            bad = np.unique(np.stack([a[same] // 4, b[same] // 4], axis=1).ravel())
            raise MeshError(f"{int(same.sum())} interior faces are wound the same way by both "
                            "of their tets (they lie on the same side of the face: the mesh "
                            f"folds over itself; first tets: {bad[:10].tolist()})")
    return _faces_at(tets, np.flatnonzero(groups.count_of == 1))


def triangle_areas_normals(verts: np.ndarray, faces: np.ndarray):
    """Areas (F,) and unit normals (F, 3) of triangles."""
    cr = np.cross(verts[faces[:, 1]] - verts[faces[:, 0]], verts[faces[:, 2]] - verts[faces[:, 0]])
    two_a = np.linalg.norm(cr, axis=1)
    normals = cr / np.maximum(two_a, 1e-300)[:, None]
    return 0.5 * two_a, normals


@dataclass
class TetMesh:
    """A validated, positively oriented tetrahedral mesh (the rest shape).

    Parameters
    ----------
    verts : (N, 3) array-like of float
        Vertex positions (world mm).
    tets : (K, 4) array-like of int
        Vertex indices of each tet.  All tets must agree in orientation: either all of
        positive volume, or all negative (a consistently reflected mesh, e.g. one built
        through a mirroring affine or by fTetWild, which winds every tet the other way),
        in which case every tet gets two vertices swapped and ``reoriented`` is True.  A
        mesh with tets of both signs is refused: swapping only the negative ones would
        hide a fold.
    dtype : torch.dtype
        Precision of the torch tensors derived from the mesh (float64 default).
    allow_disconnected : bool
        A placenta is one piece; by default a mesh in several pieces is refused.

    Raises
    ------
    MeshError
        Bad shapes or indices, NaN/inf positions, degenerate tets, tets of both
        orientations, an interior face shared by two tets on the same side of it (both
        wind it the same way: the mesh folds over itself), a face shared by more than two
        tets, or several pieces (unless ``allow_disconnected``).

    Attributes
    ----------
    verts : (N, 3) float64 numpy array, unused vertices dropped; read-only.
    tets : (K, 4) int64 numpy array, every tet positively oriented; read-only.  Neither
        can be reassigned: the mesh is validated once and what is derived from it
        (volumes, boundary faces, areas, normals, centroids) is computed once and cached.
        Cached arrays come back as read-only views (``boundary_faces``,
        ``boundary_vertices``) or as fresh copies (the methods).
    vertex_map : (N_input,) int64, new index of each input vertex (-1 for dropped ones).
    n_unused : number of input vertices used by no tet (dropped).
    reoriented : True when every input tet was negatively oriented and all were swapped.
    n_flipped_input : number of input tets that were negatively oriented (swapped): 0, or
        all of them when ``reoriented``.
    """

    verts: np.ndarray
    tets: np.ndarray
    dtype: torch.dtype = torch.float64
    allow_disconnected: bool = False
    vertex_map: np.ndarray = field(init=False)
    n_unused: int = field(init=False)
    reoriented: bool = field(init=False)
    n_flipped_input: int = field(init=False)

    def __post_init__(self):
        verts = _as_numpy(self.verts, "verts").astype(np.float64, copy=False)
        tets = _as_numpy(self.tets, "tets")
        if verts.ndim != 2 or verts.shape[1] != 3:
            raise MeshError(f"verts must have shape (N, 3), got {tuple(verts.shape)}")
        if tets.ndim != 2 or tets.shape[1] != 4:
            raise MeshError(f"tets must have shape (K, 4), got {tuple(tets.shape)}")
        if len(tets) == 0 or len(verts) == 0:
            raise MeshError(f"empty mesh: {len(verts)} vertices, {len(tets)} tets")
        if not np.issubdtype(tets.dtype, np.integer):
            if np.issubdtype(tets.dtype, np.floating) and np.all(np.mod(tets, 1) == 0):
                tets = tets.astype(np.int64)
            else:
                raise MeshError(f"tets must hold integer vertex indices, got dtype {tets.dtype}")
        tets = tets.astype(np.int64, copy=False)
        bad = ~np.isfinite(verts).all(axis=1)
        if bad.any():
            idx = np.flatnonzero(bad)
            raise MeshError(f"{len(idx)} vertices have NaN/inf coordinates "
                            f"(first: {idx[:10].tolist()})")
        out = (tets < 0) | (tets >= len(verts))
        if out.any():
            rows = np.flatnonzero(out.any(axis=1))
            raise MeshError(f"{len(rows)} tets have vertex indices outside [0, {len(verts)}) "
                            f"(first tets: {rows[:10].tolist()})")
        t0, t1, t2, t3 = tets.T
        rep = (t0 == t1) | (t0 == t2) | (t0 == t3) | (t1 == t2) | (t1 == t3) | (t2 == t3)
        if rep.any():
            rows = np.flatnonzero(rep)
            raise MeshError(f"{len(rows)} tets repeat a vertex (degenerate; first tets: "
                            f"{rows[:10].tolist()})")
        # Drop unused vertices, keep the index map.
        used = np.zeros(len(verts), bool)
        used[tets.ravel()] = True
        self.n_unused = int((~used).sum())
        self.vertex_map = np.full(len(verts), -1, np.int64)
        self.vertex_map[used] = np.arange(int(used.sum()))
        verts = verts[used]                                # a copy: the input stays writable
        if self.n_unused:
            tets = self.vertex_map[tets]
        # Degenerate tets: relative to the local edge length cubed.
        corners = tet_corners(verts, tets)                  # (3, 4, K)
        e = corners[:, 1:] - corners[:, :1]
        vol = det3_parts(e) / 6.0
        lmax2 = (e * e).sum(axis=0).max(axis=0)
        for i, j in ((2, 1), (3, 1), (3, 2)):
            d = corners[:, i] - corners[:, j]
            np.maximum(lmax2, (d * d).sum(axis=0), out=lmax2)
        centroids = np.ascontiguousarray(corners.mean(axis=1).T)
        del corners, e
        degenerate = np.abs(vol) <= 1e-10 * np.sqrt(lmax2) ** 3
        if degenerate.any():
            rows = np.flatnonzero(degenerate)
            raise MeshError(f"{len(rows)} degenerate tets (zero volume; first tets: "
                            f"{rows[:10].tolist()})")
        neg = vol < 0
        n_neg = int(neg.sum())
        if 0 < n_neg < len(tets):
            minority = np.flatnonzero(neg if n_neg <= len(tets) - n_neg else ~neg)
            raise MeshError(
                f"tets disagree in orientation: {n_neg} of {len(tets)} have negative volume "
                f"and {len(tets) - n_neg} positive, so {len(minority)} tets are inverted "
                f"relative to the rest (first tets: {minority[:10].tolist()}); the mesh is "
                "tangled (folded) or its tets are wound inconsistently")
        self.reoriented = n_neg == len(tets)
        self.n_flipped_input = n_neg
        tets = tets.copy()
        if self.reoriented:
            tets[:, 2], tets[:, 3] = tets[:, 3].copy(), tets[:, 2].copy()
            corners = tet_corners(verts, tets)
            vol = det3_parts(corners[:, 1:] - corners[:, :1]) / 6.0
            centroids = np.ascontiguousarray(corners.mean(axis=1).T)
            del corners
        bf = _check_faces(tets)
        # The mesh is immutable once validated: the derived quantities below are cached.
        verts = np.ascontiguousarray(verts)
        tets = np.ascontiguousarray(tets)
        for a in (verts, tets, vol, bf, centroids):
            a.flags.writeable = False
        object.__setattr__(self, "verts", verts)
        object.__setattr__(self, "tets", tets)
        self._cache = {"vol": vol, "bf": bf, "centroids": centroids}
        if not self.allow_disconnected:
            n_comp, comp = self.components()
            if n_comp > 1:
                sizes = np.bincount(comp)
                raise MeshError(f"mesh has {n_comp} disconnected pieces (vertex counts "
                                f"{sorted(sizes.tolist(), reverse=True)[:5]}); flatten one "
                                "placenta at a time")

    def __setattr__(self, name, value):
        # verts and tets are validated once and read-only: another mesh is another TetMesh.
        if name in ("verts", "tets") and "_cache" in self.__dict__:
            raise AttributeError(f"TetMesh.{name} cannot be reassigned (the mesh was validated "
                                 "and its derived quantities cached); build a new TetMesh")
        super().__setattr__(name, value)

    def _cached(self, key, compute):
        """The read-only array ``compute()``, computed once per mesh."""
        if key not in self._cache:
            out = compute()
            for a in (out if isinstance(out, tuple) else (out,)):
                a.flags.writeable = False
            self._cache[key] = out
        return self._cache[key]

    # ---- sizes -------------------------------------------------------------------
    @property
    def n_verts(self) -> int:
        return len(self.verts)

    @property
    def n_tets(self) -> int:
        return len(self.tets)

    # ---- topology ----------------------------------------------------------------
    def components(self):
        """Connected components of the vertex graph: ``(count, (N,) labels)``."""
        # Three edges per tet (corner 0 to the others) connect its four corners.
        pairs = np.repeat(self.tets[:, 0], 3), self.tets[:, 1:].ravel()
        n = self.n_verts
        g = sp.coo_matrix((np.ones(len(pairs[0]), np.int8), pairs), shape=(n, n))
        return csgraph.connected_components(g, directed=False)

    @property
    def boundary_faces(self) -> np.ndarray:
        """(F, 3) outward-wound boundary triangles (read-only, computed once)."""
        return self._cached("bf", lambda: boundary_faces(self.tets))

    @property
    def boundary_vertices(self) -> np.ndarray:
        """(M,) sorted indices of vertices on the boundary (read-only)."""
        def compute():
            on = np.zeros(self.n_verts, bool)
            on[self.boundary_faces.ravel()] = True
            return np.flatnonzero(on)
        return self._cached("bv", compute)

    # ---- geometry ----------------------------------------------------------------
    # The arrays returned below are fresh copies: the cached ones stay unchanged.
    def volumes(self) -> np.ndarray:
        """(K,) positive tet volumes (mm^3)."""
        return self._cache["vol"].copy()

    def tet_centroids(self) -> np.ndarray:
        """(K, 3) centroids of the tets (the mean of their four corners)."""
        return self._cached("centroids", lambda: np.ascontiguousarray(
            tet_corners(self.verts, self.tets).mean(axis=1).T)).copy()

    def _boundary_triangles(self):
        """(F,) areas and (F, 3) unit normals of the boundary faces (read-only)."""
        return self._cached("bfan", lambda: triangle_areas_normals(self.verts,
                                                                   self.boundary_faces))

    def boundary_vertex_areas(self) -> np.ndarray:
        """(N,) one third of the incident boundary-triangle areas (0 inside)."""
        def compute():
            areas, _ = self._boundary_triangles()
            # bincount adds in input order, as np.add.at would.
            return np.bincount(self.boundary_faces.ravel(), np.repeat(areas / 3.0, 3),
                               minlength=self.n_verts)
        return self._cached("bva", compute).copy()

    def boundary_vertex_normals(self) -> np.ndarray:
        """(N, 3) area-weighted outward unit normals (0 for interior vertices)."""
        def compute():
            areas, normals = self._boundary_triangles()
            w = normals * areas[:, None]
            # Corner 0 of every face, then corner 1, then 2: np.add.at's order per corner.
            idx = self.boundary_faces.T.ravel()
            out = np.stack([np.bincount(idx, np.tile(w[:, d], 3), minlength=self.n_verts)
                            for d in range(3)], axis=1)
            norm = np.linalg.norm(out, axis=1, keepdims=True)
            return np.where(norm > 0, out / np.maximum(norm, 1e-300), 0.0)
        return self._cached("bvn", compute).copy()

    def edge_inverse_parts(self):
        """Inverses of the rest edge matrices (columns ``z_i - z_0``), coordinate-major.

        Returns
        -------
        inv : (3, 3, K) read-only, ``inv[i, j]`` the entries (i, j) of the inverses
            (:func:`~torch_flatten.mat3.inv3_parts`), computed once.
        det : (K,) read-only determinants (6 x the volumes).
        """
        def compute():
            c = tet_corners(self.verts, self.tets)
            return inv3_parts(c[:, 1:] - c[:, :1])
        return self._cached("edge_inv", compute)

    def rest_inverse(self) -> torch.Tensor:
        """(K, 3, 3) inverse of the rest edge matrix ``Z_k B`` (columns z_i - z_0), from
        :meth:`edge_inverse_parts`."""
        inv, _ = self.edge_inverse_parts()
        return torch.from_numpy(stack3(inv)).to(self.dtype)

    def normalized_volumes(self) -> np.ndarray:
        """(K,) tet volumes divided by the total volume (sum 1)."""
        v = self._cache["vol"]
        return v / v.sum()

    def normalized_boundary_areas(self) -> np.ndarray:
        """(N,) boundary vertex areas divided by the total boundary area (sum 1)."""
        a = self.boundary_vertex_areas()
        return a / a.sum()

    def edges(self) -> np.ndarray:
        """(E, 2) unique undirected edges, sorted pairs."""
        pairs = np.array([[0, 1], [0, 2], [0, 3], [1, 2], [1, 3], [2, 3]])
        e = np.sort(self.tets[:, pairs].reshape(-1, 2), axis=1)
        return np.unique(e, axis=0)


def _as_numpy(a, name):
    if isinstance(a, torch.Tensor):
        return a.detach().cpu().numpy()
    try:
        return np.asarray(a)
    except Exception as exc:  # pragma: no cover - numpy's own message is clear
        raise MeshError(f"{name} is not array-like: {exc}") from exc
