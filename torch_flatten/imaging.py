"""NIfTI in, tet mesh out: loading, validation, mask preprocessing, surface, meshing, h.

Everything geometric is in world millimetres through the NIfTI affine (voxel index ->
world mm), so anisotropic voxels and oblique or mirrored (det < 0) orientations need no
special case downstream.  Barycentric coordinates are invariant under affine maps, which
is why :mod:`torch_flatten.resample` can locate points in voxel index space.

Every problem with the user's files raises :class:`InputError`, which carries the path
of the file at fault; the command line turns it into ``torch-flatten: error: <file>:
<problem>`` and exit status 2.
"""
from __future__ import annotations

import contextlib
import os
import tempfile
from dataclasses import dataclass, field

import numpy as np
import scipy.ndimage as ndi

from .errors import InputError

__all__ = ["InputError", "Volume", "load_nifti", "load_segmentation", "load_image",
           "select_label", "preprocess_mask", "PreparedMask", "extract_surface",
           "clean_surface", "tetrahedralize", "load_mesh", "save_mesh",
           "half_height_from_mask", "voxel_sizes", "check_same_grid"]

# Component size ratio (second largest / largest) above which the input is refused:
# two pieces of similar size cannot be told apart (twins, a split segmentation).
SIMILAR_PIECES_RATIO = 0.5
# The smallest mask that is meshed: voxels, and EDT depth (voxels) of its thickest point.
MIN_MASK_VOXELS = 64
MIN_MASK_DEPTH_VOX = 1.5
MIN_TETS = 50


@dataclass
class Volume:
    """A loaded NIfTI volume.

    Attributes
    ----------
    data : (X, Y, Z) or (X, Y, Z, T) numpy array (as stored; float for images).
    affine : (4, 4) float64, voxel index -> world mm.
    header : the nibabel header (copied into outputs in the same grid).
    path : the file it came from.
    """

    data: np.ndarray
    affine: np.ndarray
    header: object
    path: str

    @property
    def shape3(self):
        return tuple(self.data.shape[:3])

    @property
    def zooms(self) -> np.ndarray:
        return voxel_sizes(self.affine)

    @property
    def n_frames(self) -> int:
        return 1 if self.data.ndim == 3 else int(self.data.shape[3])


def voxel_sizes(affine) -> np.ndarray:
    """(3,) voxel sizes (mm) along the three voxel axes: column norms of the affine."""
    return np.linalg.norm(np.asarray(affine, dtype=np.float64)[:3, :3], axis=0)


def load_nifti(path, what: str = "image") -> Volume:
    """Load a NIfTI-1/2 file (``.nii`` or ``.nii.gz``) and check its geometry.

    Raises :class:`InputError` for a missing or unreadable file, a file that is not
    NIfTI, fewer than three dimensions (or a singleton spatial axis), more than four, or
    a singular / non-finite affine.
    """
    import nibabel as nib

    path = os.fspath(path)
    if not os.path.exists(path):
        raise InputError(path, f"{what} file does not exist")
    if os.path.isdir(path):
        raise InputError(path, f"{what} path is a folder, not a NIfTI file")
    if not os.access(path, os.R_OK):
        raise InputError(path, f"{what} file is not readable (permissions)")
    try:
        img = nib.load(path)
    except Exception as exc:  # nibabel raises ImageFileError, gzip/EOF errors, ...
        raise InputError(path, f"not a readable NIfTI file ({type(exc).__name__}: {exc})") from None
    if not isinstance(img, (nib.Nifti1Image, nib.Nifti2Image)):
        raise InputError(path, f"not a NIfTI file (read as {type(img).__name__}); "
                               "convert it to .nii/.nii.gz")
    shape = img.shape
    if len(shape) < 3 or min(shape[:3]) < 2:
        raise InputError(path, f"{what} is {len(shape)}D with shape {tuple(shape)}; a 3D "
                               "volume (or 4D time series) is needed, not a 2D slice")
    if len(shape) > 4 and not all(s == 1 for s in shape[4:]):
        raise InputError(path, f"{what} has {len(shape)} dimensions {tuple(shape)}; at most "
                               "4 (X, Y, Z, time) are supported")
    affine = np.asarray(img.affine, dtype=np.float64)
    if not np.isfinite(affine).all() or abs(np.linalg.det(affine[:3, :3])) < 1e-12:
        raise InputError(path, "the NIfTI affine (voxel -> world) is singular or not finite")
    try:
        data = np.asanyarray(img.dataobj)
    except Exception as exc:
        raise InputError(path, f"could not read the voxel data ({type(exc).__name__}: {exc})") from None
    if data.ndim > 4:
        data = data.reshape(data.shape[:4])
    return Volume(np.asarray(data), affine, img.header, path)


def load_segmentation(path) -> Volume:
    """Load the segmentation (labelmap) volume: 3D, or 4D with a single frame."""
    vol = load_nifti(path, "segmentation")
    if vol.data.ndim == 4:
        if vol.data.shape[3] != 1:
            raise InputError(path, f"segmentation is 4D with {vol.data.shape[3]} frames; a "
                                   "3D labelmap is needed")
        vol.data = vol.data[..., 0]
    if not np.isfinite(vol.data).all():
        raise InputError(path, "segmentation contains NaN/inf values")
    return vol


def check_same_grid(vol: Volume, ref: Volume, atol_mm: float | None = None):
    """Raise :class:`InputError` (naming ``vol.path``) if ``vol`` is not on ``ref``'s grid.

    The grids match when their shapes agree and their corner voxels land within
    ``atol_mm`` in world space (default: 1 % of the smallest voxel size, at least 1e-3 mm,
    which absorbs float32 sform/qform rounding)."""
    if atol_mm is None:
        atol_mm = max(1e-3, 0.01 * float(ref.zooms.min()))
    if vol.shape3 != ref.shape3:
        raise InputError(vol.path, f"image grid {vol.shape3} does not match the segmentation "
                                   f"grid {ref.shape3} ({ref.path})")
    # Compare where the grid's corners land in world space (mm), not raw matrix entries.
    corners = np.array(np.meshgrid(*[[0, s - 1] for s in ref.shape3], indexing="ij")).reshape(3, -1)
    corners = np.vstack([corners, np.ones(corners.shape[1])])
    dev = np.abs(vol.affine @ corners - ref.affine @ corners)[:3].max()
    if dev > atol_mm:
        raise InputError(vol.path, f"image affine does not match the segmentation's ({ref.path}): "
                                   f"voxel positions differ by up to {dev:.3g} mm")


def load_image(path, seg: Volume) -> Volume:
    """Load the image (3D or 4D) and check it lies on the segmentation's grid, finite."""
    vol = load_nifti(path, "image")
    check_same_grid(vol, seg)
    data = vol.data
    if not np.issubdtype(data.dtype, np.number) or np.iscomplexobj(data):
        raise InputError(path, f"image voxels have unsupported type {data.dtype}")
    data = data.astype(np.float32, copy=False)
    bad = ~np.isfinite(data)
    if bad.any():
        raise InputError(path, f"image contains {int(bad.sum())} NaN/inf values")
    vol.data = data
    return vol


def select_label(seg: Volume, label=None) -> np.ndarray:
    """Boolean mask of the placenta: ``seg == label``, or any non-zero voxel by default."""
    data = seg.data
    if label is None:
        mask = data != 0
        what = "non-zero voxels"
    else:
        mask = data == label
        what = f"voxels with label {label}"
    if not mask.any():
        present = np.unique(data[data != 0])[:10].tolist() if data.size else []
        hint = f" (labels present: {present})" if label is not None and present else ""
        raise InputError(seg.path, f"empty mask: the segmentation has no {what}{hint}")
    return mask


@dataclass
class PreparedMask:
    """The cleaned mask and the smooth field its surface is taken from.

    Attributes
    ----------
    mask : (X, Y, Z) bool, largest 26-connected component with holes filled.
    field : (X, Y, Z) float32, the smoothed mask; its 0.5 level set is the surface.
    n_components : number of 26-connected pieces in the raw mask.
    dropped_voxels : voxels of the pieces that were dropped.
    warnings : list of str (pieces dropped, ...).
    """

    mask: np.ndarray
    field: np.ndarray
    n_components: int
    dropped_voxels: int
    warnings: list = field(default_factory=list)


def preprocess_mask(mask: np.ndarray, zooms, path="segmentation", *, sigma_mm=None) -> PreparedMask:
    """Clean the placenta mask (Sec. 3 of the paper, as the authors' code does).

    Largest 26-connected component (refused when the second largest has more than
    ``SIMILAR_PIECES_RATIO`` of its voxels; else the rest is dropped with a warning),
    holes filled, then a Gaussian blur of ``sigma_mm`` (default: the smallest voxel size,
    i.e. about one voxel, anisotropic voxels get the same blur in mm) whose 0.5 level set
    is the surface.

    We do not dilate first (the authors dilate 1 voxel, then blur with sigma 1.5 and take
    the 0.5 level, which moves the surface outwards by about a voxel): a symmetric blur
    thresholded at 0.5 keeps the surface where the mask boundary is (halfway between
    inside and outside voxel centres) on flat parts and only rounds edges and corners.

    Raises :class:`InputError` for similar-sized pieces, a kept piece touching the volume
    border (the placenta is cut off), or a mask too small / thin to mesh.
    """
    zooms = np.asarray(zooms, dtype=np.float64)
    mask = np.asarray(mask, bool)
    notes = []
    lab, n = ndi.label(mask, structure=np.ones((3, 3, 3), bool))
    sizes = np.bincount(lab.ravel())[1:]
    order = np.argsort(-sizes, kind="stable")
    keep = order[0] + 1
    dropped = int(sizes.sum() - sizes[order[0]])
    if n > 1:
        second = sizes[order[1]]
        msg = (f"mask has {n} separate pieces (26-connected) of {sorted(sizes.tolist(), reverse=True)[:5]} "
               "voxels")
        if second > SIMILAR_PIECES_RATIO * sizes[order[0]]:
            raise InputError(path, msg + f"; the two largest are of similar size ({sizes[order[0]]} "
                                   f"and {second}), so it is unclear which is the placenta: "
                                   "select one with --label or fix the segmentation")
        notes.append(msg + f"; kept the largest ({sizes[order[0]]} voxels), dropped {dropped}")
    mask = lab == keep
    border = np.zeros_like(mask)
    border[[0, -1]] = border[:, [0, -1]] = border[:, :, [0, -1]] = True
    n_border = int((mask & border).sum())
    if n_border:
        raise InputError(path, f"mask touches the volume border ({n_border} voxels on the "
                               "outermost slices): the placenta is cut off; pad the volume "
                               "or fix the segmentation")
    mask = ndi.binary_fill_holes(mask)
    nvox = int(mask.sum())
    depth = ndi.distance_transform_edt(np.pad(mask, 1)).max()
    if nvox < MIN_MASK_VOXELS or depth < MIN_MASK_DEPTH_VOX:
        raise InputError(path, f"mask too small to mesh ({nvox} voxels, at most {depth:.1f} "
                               f"voxels deep; need >= {MIN_MASK_VOXELS} voxels and >= "
                               f"{MIN_MASK_DEPTH_VOX} deep)")
    sigma_mm = float(zooms.min()) if sigma_mm is None else float(sigma_mm)
    sigma = sigma_mm / zooms if sigma_mm > 0 else np.zeros(3)
    # Pad so the blur and marching cubes see background all round.
    field_ = ndi.gaussian_filter(mask.astype(np.float32), sigma=sigma, mode="constant")
    if field_.max() <= 0.5:
        raise InputError(path, f"mask too small to mesh: it vanishes after smoothing "
                               f"(sigma {sigma_mm:.2g} mm); {nvox} voxels")
    return PreparedMask(mask, field_.astype(np.float32), int(n), dropped, notes)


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


@contextlib.contextmanager
def _private_cwd():
    """Run inside a fresh temporary directory (fTetWild writes ``__tracked_surface.stl``
    into the current directory); restore the old one after, remove the temporary one."""
    old = os.getcwd()
    with tempfile.TemporaryDirectory(prefix="torch_flatten_tetwild_") as tmp:
        os.chdir(tmp)
        try:
            yield tmp
        finally:
            os.chdir(old)


# Measured tets per (volume / edge^3) of fTetWild with coarsen=True on placenta-like slabs;
# used to turn a target tet count into an edge length (refined by one re-run if far off).
_TETS_PER_EDGE3 = 7.5


def tetrahedralize(verts, faces, target_tets: int = 6500, *, path="segmentation",
                   epsilon: float = 3e-3, max_tries: int = 2, tolerance: float = 0.5,
                   num_threads: int = 0):
    """Tetrahedralise a closed surface with fTetWild (pytetwild), near ``target_tets``.

    The ideal edge length is chosen from the enclosed volume so that about
    ``target_tets`` tets result; when the count is off by more than ``tolerance``
    (relative), the edge length is rescaled by ``(count/target)^(1/3)`` and meshed again,
    at most ``max_tries`` runs.  fTetWild runs in a private temporary directory (it
    writes ``__tracked_surface.stl`` into the current one) and is not reproducible run to
    run: keep the mesh it returns (:func:`save_mesh`) and pass it back in for reruns.

    Returns
    -------
    verts : (N, 3) float64, tets : (K, 4) int64 (orientation fixed later by TetMesh),
    info : dict with ``edge_length_mm``, ``tries``, ``n_tets``.
    """
    import pytetwild

    verts = np.asarray(verts, np.float64)
    faces = np.asarray(faces, np.int64)
    vol = abs(_signed_volume(verts, faces))
    diag = float(np.linalg.norm(verts.max(0) - verts.min(0)))
    edge = (vol * _TETS_PER_EDGE3 / max(int(target_tets), 1)) ** (1.0 / 3.0)
    best = None
    tries = 0
    for tries in range(1, max_tries + 1):
        with _private_cwd():
            try:
                v, t = pytetwild.tetrahedralize(verts, faces.astype(np.int32),
                                                edge_length_fac=edge / diag,
                                                epsilon=epsilon, coarsen=True,
                                                num_threads=num_threads, quiet=True)
            except Exception as exc:
                raise InputError(path, f"tetrahedral meshing failed ({type(exc).__name__}: "
                                       f"{exc})") from None
        n = len(t)
        if best is None or abs(np.log(max(n, 1) / target_tets)) < abs(np.log(max(len(best[1]), 1) / target_tets)):
            best = (v, t, edge)
        if n > 0 and abs(n / target_tets - 1.0) <= tolerance:
            break
        edge = edge * (max(n, 1) / target_tets) ** (1.0 / 3.0)
    v, t, edge = best
    if len(t) < MIN_TETS:
        raise InputError(path, f"mask too small to mesh: fTetWild returned {len(t)} tets")
    return (np.asarray(v, np.float64), np.asarray(t, np.int64),
            {"edge_length_mm": float(edge), "tries": tries, "n_tets": int(len(t))})


def half_height_from_mask(mask: np.ndarray, zooms, percentile: float = 95.0) -> float:
    """Half thickness ``h`` (mm): ``percentile`` of the Euclidean distance transform
    inside the mask, with the voxel sizes as sampling (the paper's estimate)."""
    mask = np.pad(np.asarray(mask, bool), 1)
    edt = ndi.distance_transform_edt(mask, sampling=np.asarray(zooms, np.float64))
    return float(np.percentile(edt[mask], percentile))


def save_mesh(path, verts, tets, **extra):
    """Write a mesh ``.npz`` (``verts`` (N,3) world mm, ``tets`` (K,4)) atomically."""
    from .outputs import atomic_path

    with atomic_path(path) as tmp:
        with open(tmp, "wb") as fh:
            np.savez_compressed(fh, verts=np.asarray(verts, np.float64),
                                tets=np.asarray(tets, np.int64), **extra)


def load_mesh(path):
    """Read a mesh saved by :func:`save_mesh` (``.npz`` with ``verts`` and ``tets``), or
    any mesh file pyvista reads (``.vtu``, ``.vtk``, ...) holding tetrahedra.

    Returns ``(verts (N,3) float64, tets (K,4) int64)``; :class:`InputError` otherwise.
    """
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise InputError(path, "mesh file does not exist")
    try:
        if path.endswith(".npz"):
            with np.load(path, allow_pickle=False) as z:
                if "verts" not in z or "tets" not in z:
                    raise InputError(path, f"mesh .npz needs arrays 'verts' and 'tets', has "
                                           f"{sorted(z.files)}")
                verts, tets = np.asarray(z["verts"], np.float64), np.asarray(z["tets"])
        else:
            import pyvista as pv

            grid = pv.read(path)
            cells = grid.cells_dict
            tet = cells.get(10)  # VTK_TETRA
            if tet is None:
                raise InputError(path, "mesh file holds no tetrahedra")
            verts, tets = np.asarray(grid.points, np.float64), np.asarray(tet)
    except InputError:
        raise
    except Exception as exc:
        raise InputError(path, f"could not read the mesh ({type(exc).__name__}: {exc})") from None
    if verts.ndim != 2 or verts.shape[1] != 3 or tets.ndim != 2 or tets.shape[1] != 4:
        raise InputError(path, f"mesh arrays have shapes verts {verts.shape}, tets {tets.shape}; "
                               "expected (N, 3) and (K, 4)")
    return verts, tets.astype(np.int64)
