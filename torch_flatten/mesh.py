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

__all__ = ["MeshError", "TetMesh", "tet_signed_volumes", "boundary_faces",
           "triangle_areas_normals"]


# Faces opposite vertex 0..3, wound outward for a positively oriented tet.
_LOCAL_FACES = np.array([[1, 2, 3], [0, 3, 2], [0, 1, 3], [0, 2, 1]])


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
    v = verts[tets]
    e = v[:, 1:] - v[:, :1]                      # (K, 3, 3) rows are edges
    return np.linalg.det(e) / 6.0 if len(tets) else np.zeros(0)


def _unique_faces(key: np.ndarray):
    """``np.unique(key, axis=0, return_inverse=True, return_counts=True)[1:]`` for (F, 3)
    sorted non-negative vertex triples, with ``inverse`` flat.

    The rows are packed into one int64 each (base ``max + 1``, which keeps their
    lexicographic order), so the sort is over integers rather than over row views, 10-30x
    faster; beyond 2^21 vertices, where the packing would overflow, it falls back to rows.
    """
    base = int(key.max()) + 1 if len(key) else 1
    if base > 1 << 21:
        _, inverse, counts = np.unique(key, axis=0, return_inverse=True, return_counts=True)
        return inverse.reshape(-1), counts
    k = key.astype(np.int64)
    packed = (k[:, 0] * base + k[:, 1]) * base + k[:, 2]
    _, inverse, counts = np.unique(packed, return_inverse=True, return_counts=True)
    return inverse.reshape(-1), counts


def boundary_faces(tets: np.ndarray) -> np.ndarray:
    """Faces that belong to exactly one tet, wound so their normal points outwards.

    Parameters
    ----------
    tets : (K, 4) int array of positively oriented tets.

    Returns
    -------
    (F, 3) int array.
    """
    faces = tets[:, _LOCAL_FACES].reshape(-1, 3)
    inverse, counts = _unique_faces(np.sort(faces, axis=1))
    return faces[counts[inverse] == 1]


def _check_faces(tets: np.ndarray) -> np.ndarray:
    """Check that the positively oriented ``tets`` fit together; return the boundary faces.

    In a consistently oriented manifold mesh every interior face is shared by exactly two
    tets, one on each side, and so is traversed in opposite directions by their outward
    windings.  A face wound the same way by both tets has both on the same side of it
    (the mesh folds over itself there) although each tet alone is positive.
    """
    faces = tets[:, _LOCAL_FACES].reshape(-1, 3)
    key = np.sort(faces, axis=1)
    # Parity of the winding relative to the sorted order: even for a cyclic rotation.
    rot = (faces == key[:, :1]).argmax(axis=1)
    even = faces[np.arange(len(faces)), (rot + 1) % 3] == key[:, 1]
    inverse, counts = _unique_faces(key)
    tet_of = np.repeat(np.arange(len(tets)), 4)
    over = counts[inverse] > 2
    if over.any():
        n = int((counts > 2).sum())
        raise MeshError(f"{n} faces are shared by more than two tets (a non-manifold mesh; "
                        f"first tets: {np.unique(tet_of[over])[:10].tolist()})")
    shared = np.flatnonzero(counts[inverse] == 2)
    if len(shared):
        order = shared[np.argsort(inverse[shared], kind="stable")]
        a, b = order[0::2], order[1::2]            # the two sides of each interior face
        same = even[a] == even[b]
        if same.any():
            bad = np.unique(np.stack([tet_of[a[same]], tet_of[b[same]]], axis=1).ravel())
            raise MeshError(f"{int(same.sum())} interior faces are wound the same way by both "
                            "of their tets (they lie on the same side of the face: the mesh "
                            f"folds over itself; first tets: {bad[:10].tolist()})")
    return faces[counts[inverse] == 1]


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
    verts : (N, 3) float64 numpy array, unused vertices dropped.
    tets : (K, 4) int64 numpy array, every tet positively oriented.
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
        rep = (np.sort(tets, axis=1)[:, 1:] == np.sort(tets, axis=1)[:, :-1]).any(axis=1)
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
        verts = verts[used]
        tets = self.vertex_map[tets]
        # Degenerate tets: relative to the local edge length cubed.
        vol = tet_signed_volumes(verts, tets)
        e = verts[tets[:, [1, 2, 3, 2, 3, 3]]] - verts[tets[:, [0, 0, 0, 1, 1, 2]]]
        lmax = np.linalg.norm(e, axis=2).max(axis=1)
        degenerate = np.abs(vol) <= 1e-10 * lmax ** 3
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
        self._cache = {"bf": _check_faces(tets)}
        self.verts = np.ascontiguousarray(verts)
        self.tets = np.ascontiguousarray(tets)
        if not self.allow_disconnected:
            n_comp, comp = self.components()
            if n_comp > 1:
                sizes = np.bincount(comp)
                raise MeshError(f"mesh has {n_comp} disconnected pieces (vertex counts "
                                f"{sorted(sizes.tolist(), reverse=True)[:5]}); flatten one "
                                "placenta at a time")
        self._cache = {}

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
        pairs = self.tets[:, [0, 1, 2, 0, 1, 2]].ravel(), self.tets[:, [1, 2, 3, 3, 3, 0]].ravel()
        n = self.n_verts
        g = sp.coo_matrix((np.ones(len(pairs[0])), pairs), shape=(n, n))
        return csgraph.connected_components(g, directed=False)

    @property
    def boundary_faces(self) -> np.ndarray:
        """(F, 3) outward-wound boundary triangles."""
        if "bf" not in self._cache:
            self._cache["bf"] = boundary_faces(self.tets)
        return self._cache["bf"]

    @property
    def boundary_vertices(self) -> np.ndarray:
        """(M,) sorted indices of vertices on the boundary."""
        return np.unique(self.boundary_faces)

    # ---- geometry ----------------------------------------------------------------
    def volumes(self) -> np.ndarray:
        """(K,) positive tet volumes (mm^3)."""
        return tet_signed_volumes(self.verts, self.tets)

    def boundary_vertex_areas(self) -> np.ndarray:
        """(N,) one third of the incident boundary-triangle areas (0 inside)."""
        areas, _ = triangle_areas_normals(self.verts, self.boundary_faces)
        out = np.zeros(self.n_verts)
        np.add.at(out, self.boundary_faces.ravel(), np.repeat(areas / 3.0, 3))
        return out

    def boundary_vertex_normals(self) -> np.ndarray:
        """(N, 3) area-weighted outward unit normals (0 for interior vertices)."""
        areas, normals = triangle_areas_normals(self.verts, self.boundary_faces)
        out = np.zeros((self.n_verts, 3))
        for c in range(3):
            np.add.at(out, self.boundary_faces[:, c], normals * areas[:, None])
        norm = np.linalg.norm(out, axis=1, keepdims=True)
        return np.where(norm > 0, out / np.maximum(norm, 1e-300), 0.0)

    def rest_inverse(self) -> torch.Tensor:
        """(K, 3, 3) inverse of the rest edge matrix ``Z_k B`` (columns z_i - z_0)."""
        e = (self.verts[self.tets[:, 1:]] - self.verts[self.tets[:, :1]]).transpose(0, 2, 1)
        return torch.from_numpy(np.linalg.inv(e)).to(self.dtype)

    def normalized_volumes(self) -> np.ndarray:
        """(K,) tet volumes divided by the total volume (sum 1)."""
        v = self.volumes()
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
