"""Mask field to closed surface: marching cubes in world millimetres with outward
winding, then clean-up (merged vertices, no degenerate faces, the largest piece).

Used by the fTetWild mesher (:mod:`torch_flatten.meshing`), which tetrahedralises the
surface; the lattice mesher works on the mask directly and needs no surface.
"""
from __future__ import annotations

import numpy as np

from .errors import InputError

__all__ = ["extract_surface", "clean_surface"]


def extract_surface(field_: np.ndarray, affine, level: float = 0.5):
    """Closed surface of ``field_ >= level`` in world mm, wound with outward normals.

    Marching cubes runs on the zero-padded field in voxel index space; the vertices are
    then mapped through the affine.  The winding is fixed from the sign of the enclosed
    volume after the mapping, so it is outward whether or not the affine flips
    handedness (det < 0).

    Returns
    -------
    verts : (V, 3) float64 world mm.
    faces : (F, 3) int64, outward.
    """
    from skimage.measure import marching_cubes

    pad = 1
    f = np.pad(np.asarray(field_, np.float32), pad)
    verts, faces, _, _ = marching_cubes(f, level=level, allow_degenerate=False)
    verts = verts.astype(np.float64) - pad
    affine = np.asarray(affine, np.float64)
    world = verts @ affine[:3, :3].T + affine[:3, 3]
    faces = faces.astype(np.int64)
    if _signed_volume(world, faces) < 0:
        faces = faces[:, ::-1].copy()
    return world, faces


def _signed_volume(verts, faces):
    v = verts[faces]
    return float(np.einsum("ij,ij->i", v[:, 0], np.cross(v[:, 1], v[:, 2])).sum() / 6.0)


def clean_surface(verts, faces, path="segmentation", max_faces=None):
    """Merge duplicate vertices, drop degenerate faces, keep the largest closed piece.

    Optionally decimates to ``max_faces`` (needs trimesh's quadric decimation backend,
    skipped with no error when it is not installed: fTetWild simplifies within its
    envelope anyway).  Returns ``(verts, faces)`` outward wound.
    """
    import trimesh

    m = trimesh.Trimesh(verts, faces, process=True, validate=False)
    m.update_faces(m.nondegenerate_faces())
    m.remove_unreferenced_vertices()
    parts = m.split(only_watertight=False)
    if len(parts) > 1:
        m = max(parts, key=lambda p: abs(p.volume) if p.is_watertight else p.area)
    if max_faces is not None and len(m.faces) > max_faces:
        try:
            m = m.simplify_quadric_decimation(face_count=int(max_faces))
        except Exception:  # backend (fast_simplification) missing
            pass
    v = np.asarray(m.vertices, np.float64)
    f = np.asarray(m.faces, np.int64)
    if len(f) < 4:
        raise InputError(path, "mask too small to mesh: its surface has fewer than 4 triangles")
    if _signed_volume(v, f) < 0:
        f = f[:, ::-1].copy()
    return v, f
