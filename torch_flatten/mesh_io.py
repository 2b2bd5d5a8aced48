"""Mesh files: the ``.npz`` mesh (``mesh.npz``, the cohort's ``.mesh_cache`` entries),
``.vtu`` output meshes, and any tet mesh file meshio reads.

Readers check what they return (array shapes, finite coordinates, integer indices) and
raise :class:`InputError` naming the file (:func:`load_mesh`) or ``ValueError`` saying
what is wrong (:func:`load_cached_mesh`, whose caller meshes again); writers are atomic
(:func:`torch_flatten.outputs.atomic_path`).
"""
from __future__ import annotations

import json
import os

import numpy as np

from .errors import InputError

__all__ = ["save_mesh", "load_mesh", "load_cached_mesh", "write_vtu"]


def save_mesh(path, verts, tets, **extra):
    """Write a mesh ``.npz`` (``verts`` (N,3) world mm, ``tets`` (K,4)) atomically;
    ``extra`` arrays are stored beside them (the mesh cache's ``info``)."""
    from .outputs import atomic_path

    with atomic_path(path) as tmp:
        with open(tmp, "wb") as fh:
            np.savez_compressed(fh, verts=np.asarray(verts, np.float64),
                                tets=np.asarray(tets, np.int64), **extra)


def _meshio_read(path):
    """``meshio.read`` without its failure mode: on a file it cannot parse, meshio prints
    the error and calls ``sys.exit(1)``; here the format's reader raises instead."""
    import pathlib

    import meshio

    formats = []
    ext = ""
    for suffix in reversed(pathlib.Path(path).suffixes):
        ext = (suffix + ext).lower()
        formats += meshio.extension_to_filetypes.get(ext, [])
    if not formats:
        raise InputError(path, f"unknown mesh file type {ext or '(no extension)'!r}; use the "
                               ".npz written by torch-flatten or a format meshio reads "
                               "(.vtu, .vtk, .msh, .mesh, ...)")
    readers = getattr(getattr(meshio, "_helpers", None), "reader_map", None)
    if readers is None:                 # a meshio without the reader table
        try:
            return meshio.read(path, file_format=formats[0])
        except SystemExit:
            raise InputError(path, f"could not read the mesh as {formats[0]}") from None
    errors = []
    for fmt in formats:
        try:
            return readers[fmt](path)
        except Exception as exc:
            errors.append(f"as {fmt}: {type(exc).__name__}: {exc}")
    raise InputError(path, f"could not read the mesh ({'; '.join(errors)})")


def load_mesh(path):
    """Read a mesh saved by :func:`save_mesh` (``.npz`` with ``verts`` and ``tets``), or
    any mesh file meshio reads (``.vtu``, ``.vtk``, ``.msh``, ``.mesh``, ...) holding
    linear tetrahedra (all its ``tetra`` cell blocks, in order).

    Returns ``(verts (N,3) float64, tets (K,4) int64)``; :class:`InputError` for a missing
    or unreadable file, no tetrahedra, wrong array shapes, non-numeric or non-finite
    coordinates, or tet indices that are not integers.  Whether the tets make a usable
    mesh (index range, orientation, ...) is :class:`~torch_flatten.mesh.TetMesh`'s check.
    """
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise InputError(path, "mesh file does not exist")
    try:
        if path.lower().endswith(".npz"):
            with np.load(path, allow_pickle=False) as z:
                if "verts" not in z or "tets" not in z:
                    raise InputError(path, f"mesh .npz needs arrays 'verts' and 'tets', has "
                                           f"{sorted(z.files)}")
                verts, tets = np.asarray(z["verts"]), np.asarray(z["tets"])
        else:
            m = _meshio_read(path)
            blocks = [np.asarray(c.data) for c in m.cells if c.type == "tetra"]
            if not blocks:
                kinds = sorted({c.type for c in m.cells})
                raise InputError(path, "mesh file holds no tetrahedra"
                                       + (f" (cells: {kinds})" if kinds else ""))
            verts, tets = np.asarray(m.points), np.concatenate(blocks)
    except InputError:
        raise
    except Exception as exc:
        raise InputError(path, f"could not read the mesh ({type(exc).__name__}: {exc})") from None
    if verts.ndim != 2 or verts.shape[1] != 3 or tets.ndim != 2 or tets.shape[1] != 4:
        raise InputError(path, f"mesh arrays have shapes verts {verts.shape}, tets {tets.shape}; "
                               "expected (N, 3) and (K, 4)")
    if verts.dtype == bool or not (np.issubdtype(verts.dtype, np.integer)
                                   or np.issubdtype(verts.dtype, np.floating)):
        raise InputError(path, f"mesh vertex coordinates have unsupported type {verts.dtype}")
    verts = verts.astype(np.float64)
    if not np.isfinite(verts).all():
        raise InputError(path, f"{int((~np.isfinite(verts).all(axis=1)).sum())} mesh vertices "
                               "have NaN/inf coordinates")
    if np.issubdtype(tets.dtype, np.floating):
        if not (np.isfinite(tets).all() and np.all(tets == np.round(tets))):
            raise InputError(path, "mesh tet indices are not integers")
    elif tets.dtype == bool or not np.issubdtype(tets.dtype, np.integer):
        raise InputError(path, f"mesh tet indices have unsupported type {tets.dtype}")
    if tets.size and (tets.min() < np.iinfo(np.int64).min / 2 or tets.max() > np.iinfo(np.int64).max / 2):
        raise InputError(path, "mesh tet indices are out of any vertex range")
    return verts, tets.astype(np.int64)


def load_cached_mesh(path):
    """``(verts, tets, info)`` of a ``.mesh_cache`` entry, checked to be a usable tet
    mesh; raises ``ValueError`` saying what is wrong (the caller meshes again)."""
    with np.load(path, allow_pickle=False) as z:
        if "verts" not in z.files or "tets" not in z.files:
            raise ValueError(f"no 'verts' / 'tets' arrays (has {sorted(z.files)})")
        verts, tets = np.asarray(z["verts"]), np.asarray(z["tets"])
        info = json.loads(str(z["info"])) if "info" in z.files else {}
    if verts.ndim != 2 or verts.shape[1] != 3 or tets.ndim != 2 or tets.shape[1] != 4:
        raise ValueError(f"arrays of shapes verts {verts.shape}, tets {tets.shape}; "
                         "expected (N, 3) and (K, 4)")
    if not len(tets) or not np.issubdtype(tets.dtype, np.integer):
        raise ValueError(f"{len(tets)} tets of type {tets.dtype}")
    verts, tets = verts.astype(np.float64), tets.astype(np.int64)
    if not np.isfinite(verts).all():
        raise ValueError("non-finite vertex coordinates")
    if tets.min() < 0 or tets.max() >= len(verts):
        raise ValueError(f"tet vertex indices {tets.min()}..{tets.max()} outside 0.."
                         f"{len(verts) - 1}")
    e = verts[tets[:, 1:]] - verts[tets[:, :1]]
    if not (np.abs(np.linalg.det(e)) > 0).all():
        raise ValueError("degenerate (zero-volume) tets")
    if not isinstance(info, dict):
        info = {}
    return verts, tets, info


def write_vtu(path, verts, tets, point_data=None, cell_data=None):
    """Write a tet mesh as a VTK UnstructuredGrid (``.vtu``, XML, zlib-compressed binary,
    as ParaView reads it) with point and cell data.

    Written with meshio in Python, so a failed write (disk full, ...) raises
    :class:`OutputWriteError` instead of aborting the process inside VTK.
    """
    import meshio

    from .outputs import atomic_path

    verts = np.asarray(verts, np.float64)
    tets = np.asarray(tets, np.int64)
    mesh = meshio.Mesh(verts, [("tetra", tets)],
                       point_data={k: np.asarray(v) for k, v in (point_data or {}).items()},
                       cell_data={k: [np.asarray(v)] for k, v in (cell_data or {}).items()})
    with atomic_path(path) as tmp:
        # UInt64 block headers: no 4 GiB limit per array.
        meshio.vtu.write(tmp, mesh, binary=True, compression="zlib", header_type="UInt64")
