"""Cohort atlas: the flat volumes of a cohort resampled onto one common grid, with
per-voxel mean, standard deviation and count maps.

Every usable subject of a cohort output folder (``torch-flatten cohort``; layout of
docs/outputs.md) is read from its own template grid and resampled onto one
:class:`AtlasGrid`, in one of two frames (docs/atlas.md):

``"mm"``
    template millimetres as they are (x, y in the template plane, z = +h fetal,
    z = -h maternal).  Nothing is re-centred: the pose is the one the flattening chose.
``"radius"``
    x, y measured from the in-plane centroid of the subject's ``flat_mask`` in units of
    its in-plane radius, z in units of its h (so the fetal and maternal planes of every
    subject are z = +1 and z = -1).  The **radius** is sqrt(2) times the RMS in-plane
    distance of the ``flat_mask`` voxel centres from their centroid (all slices): the
    radius of a uniform disc, sqrt((a^2 + b^2) / 2) for an ellipse of semi-axes a, b.

Resampling (:func:`resample_subject`, shared by :func:`build_atlas` and
:class:`torch_flatten.data.FlattenedCohort` ``grid=``): the subject's ``flat_mask`` is
interpolated trilinearly to a *fraction*, and a common voxel is **covered** by the
subject where that fraction is >= :data:`COVER` (0.5).  Over covered voxels the image is
interpolated trilinearly over the ``flat_mask`` voxels only (weights renormalised, so the
zeros around the placenta do not leak in) and the labels are read at the nearest
``flat_mask`` voxel.

Statistics: ``count`` is the number of subjects covering a voxel; ``mean`` the mean of
their values (NaN where ``count`` is 0); ``std`` the sample standard deviation with
``ddof`` = :data:`STD_DDOF` = 1 (NaN where ``count`` < 2).  Frames of a 4D image are
treated independently; every used subject has the same number of frames.
"""
from __future__ import annotations

import contextlib
import csv
import io
import json
import math
import os
from collections import Counter
from dataclasses import dataclass, field

import numpy as np

from . import outputs
from .errors import ArgumentError, InputError

__all__ = ["AtlasGrid", "SubjectFrame", "AtlasSubject", "LeftOut", "Atlas", "Resampled",
           "build_atlas", "common_grid", "list_subjects", "subject_frame",
           "resample_subject", "load_aligned", "write_atlas", "write_picture",
           "check_atlas_dir", "staged_atlas_dir",
           "FRAMES", "COVER", "STD_DDOF", "ATLAS_FILES"]

#: The common frames.
FRAMES = ("mm", "radius")
#: A subject covers a common voxel where its interpolated flat_mask is at least this.
COVER = 0.5
#: ``std`` is the sample standard deviation (divides by count - 1).
STD_DDOF = 1
#: The files of an atlas folder (what ``--force`` may replace).
ATLAS_FILES = ("mean.nii.gz", "std.nii.gz", "count.nii.gz", "stack.npy", "subjects.csv",
               "atlas.json", "atlas.png")
#: What an atlas folder is, for the output-folder checks of :mod:`torch_flatten.outputs`.
ATLAS_OUTPUT = outputs.OutputKind("atlas", ATLAS_FILES, "atlas.json", "atlas")
#: The largest common grid accepted (voxels), against a spacing typed in the wrong unit.
MAX_GRID_VOXELS = 1 << 26
# Snap resampling points this close to a voxel centre onto it: coinciding grids then
# resample exactly instead of blending in 1e-16 of a neighbour.
_SNAP = 1e-6


# ---------------------------------------------------------------------------------------
# Grids and frames
# ---------------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class AtlasGrid:
    """The common grid of an atlas.

    Attributes
    ----------
    frame : ``"mm"`` or ``"radius"`` (module docstring).
    shape : (X, Y, Z) voxels.
    affine : (4, 4) float64, voxel index -> frame coordinates (mm in the ``mm`` frame;
        radii in x, y and h in z in the ``radius`` frame).
    """

    frame: str
    shape: tuple
    affine: np.ndarray

    def __post_init__(self):
        if self.frame not in FRAMES:
            raise ArgumentError("frame", f"must be one of {', '.join(FRAMES)} (got "
                                         f"{self.frame!r})")
        shape = tuple(int(s) for s in self.shape)
        if len(shape) != 3 or min(shape) < 1:
            raise ArgumentError("shape", f"must be three sizes >= 1 (got {self.shape})")
        aff = np.array(self.affine, np.float64)
        if aff.shape != (4, 4) or not np.all(np.isfinite(aff)) \
                or abs(np.linalg.det(aff[:3, :3])) < 1e-12:
            raise ArgumentError("affine", "must be a finite invertible 4x4 matrix")
        aff.setflags(write=False)
        object.__setattr__(self, "shape", shape)
        object.__setattr__(self, "affine", aff)

    @property
    def units(self) -> str:
        return "mm" if self.frame == "mm" else "x, y: in-plane radii from the centroid; z: h"

    @property
    def spacing(self) -> tuple:
        """Voxel size along each axis, in frame units."""
        return tuple(float(v) for v in np.linalg.norm(self.affine[:3, :3], axis=0))

    def points(self) -> np.ndarray:
        """(X*Y*Z, 3) float64 frame coordinates of the voxel centres (C order)."""
        ijk = np.stack(np.meshgrid(*[np.arange(n, dtype=np.float64) for n in self.shape],
                                   indexing="ij"), -1).reshape(-1, 3)
        return ijk @ self.affine[:3, :3].T + self.affine[:3, 3]

    def same(self, other) -> bool:
        return (isinstance(other, AtlasGrid) and self.frame == other.frame
                and self.shape == other.shape and np.allclose(self.affine, other.affine,
                                                              rtol=0, atol=1e-9))

    def to_json(self) -> dict:
        return {"frame": self.frame, "shape": list(self.shape),
                "affine": self.affine.tolist(), "spacing": list(self.spacing),
                "units": self.units}

    @classmethod
    def from_json(cls, d) -> "AtlasGrid":
        return cls(d["frame"], tuple(d["shape"]), np.asarray(d["affine"], np.float64))

    @classmethod
    def load(cls, atlas_dir) -> "AtlasGrid":
        """The grid of an atlas folder (its ``atlas.json``)."""
        path = os.path.join(os.fspath(atlas_dir), "atlas.json")
        try:
            with open(path) as fh:
                return cls.from_json(json.load(fh)["grid"])
        except (OSError, ValueError, KeyError, TypeError) as exc:
            raise InputError(path, f"not a torch_flatten atlas ({type(exc).__name__}: "
                                   f"{exc})") from None


@dataclass(frozen=True)
class SubjectFrame:
    """Where a subject sits in the common frame.

    Attributes
    ----------
    frame : ``"mm"`` or ``"radius"``.
    h_mm : the subject's template half height (metrics.json ``h_mm``; NaN when absent,
        which only the ``radius`` frame refuses).
    centre_mm : (cx, cy), in-plane centroid of the flat_mask voxel centres, template mm.
    radius_mm : sqrt(2) x RMS in-plane distance of those centres from the centroid.
    """

    frame: str
    h_mm: float
    centre_mm: tuple
    radius_mm: float

    @property
    def to_template(self) -> np.ndarray:
        """(4, 4) float64: frame coordinates -> this subject's template mm."""
        t = np.eye(4)
        if self.frame == "radius":
            t[0, 0] = t[1, 1] = self.radius_mm
            t[2, 2] = self.h_mm
            t[:2, 3] = self.centre_mm
        return t


def subject_frame(mask, affine, h_mm, frame) -> SubjectFrame:
    """The :class:`SubjectFrame` of a flat mask (X, Y, Z) bool on template ``affine``
    (4, 4) with half height ``h_mm``.  Raises ``ValueError`` for an empty mask, or, in
    the ``radius`` frame, a missing or non-positive h or a zero radius."""
    if frame not in FRAMES:
        raise ArgumentError("frame", f"must be one of {', '.join(FRAMES)} (got {frame!r})")
    ijk = np.argwhere(np.asarray(mask, bool)).astype(np.float64)
    if not len(ijk):
        raise ValueError("flat_mask is empty")
    aff = np.asarray(affine, np.float64)
    xy = ijk @ aff[:2, :3].T + aff[:2, 3]
    c = xy.mean(0)
    radius = float(np.sqrt(2.0 * np.mean(np.sum((xy - c) ** 2, 1))))
    h = float(h_mm) if h_mm is not None else math.nan
    if frame == "radius":
        if not (math.isfinite(h) and h > 0):
            raise ValueError(f"metrics.json h_mm is {h_mm!r}: the radius frame needs h > 0")
        if not radius > 0:
            raise ValueError("flat_mask has zero in-plane radius")
    return SubjectFrame(frame, h, (float(c[0]), float(c[1])), radius)


# ---------------------------------------------------------------------------------------
# Resampling (one function, for the atlas and for the aligned dataset)
# ---------------------------------------------------------------------------------------
@dataclass
class Resampled:
    """One subject on the common grid.

    Attributes
    ----------
    image : (X, Y, Z, T) float32, NaN outside ``mask`` (None when not asked for).
    mask : (X, Y, Z) bool, the covered voxels (``fraction >= COVER``).
    fraction : (X, Y, Z) float32, the trilinearly interpolated flat_mask.
    labels : (X, Y, Z) uint8, flat_labels at the nearest flat_mask voxel, 0 outside
        ``mask``.
    frame : the subject's :class:`SubjectFrame`.
    """

    image: np.ndarray | None
    mask: np.ndarray
    fraction: np.ndarray
    labels: np.ndarray
    frame: SubjectFrame


def _subject_points(grid, frame, subject_affine):
    """(P, 3) subject voxel index of every common voxel centre."""
    m = np.linalg.inv(np.asarray(subject_affine, np.float64)) @ frame.to_template \
        @ grid.affine
    ijk = np.stack(np.meshgrid(*[np.arange(n, dtype=np.float64) for n in grid.shape],
                               indexing="ij"), -1).reshape(-1, 3)
    pts = ijk @ m[:3, :3].T + m[:3, 3]
    near = np.round(pts)
    return np.where(np.abs(pts - near) < _SNAP, near, pts)


def resample_subject(sample, frame, grid, *, image=True) -> Resampled:
    """Resample one subject onto ``grid``.

    Parameters
    ----------
    sample : the sample dict of :func:`torch_flatten.data.load_sample` (``mask``
        (1, X0, Y0, Z0), ``labels``, ``affine``, and ``image`` (C, X0, Y0, Z0) when
        ``image``).
    frame : the subject's :class:`SubjectFrame` (:func:`subject_frame`).
    grid : the common :class:`AtlasGrid`.
    image : also resample the image.

    Memory: the subject's own volumes, plus about 100 bytes per common voxel and 24 per
    common voxel and frame (transient).
    """
    import torch

    from .resample import sample_linear, sample_nearest

    if frame.frame != grid.frame:
        raise ArgumentError("frame", f"subject frame {frame.frame!r} is not the grid's "
                                     f"{grid.frame!r}")
    mask = sample["mask"][0]
    pts = torch.from_numpy(_subject_points(grid, frame, sample["affine"].numpy()))
    frac = sample_linear(mask.to(torch.float32), pts).numpy()
    cover = frac >= COVER - 1e-6
    n = int(np.prod(grid.shape))
    labels = np.zeros(n, np.uint8)
    at = pts[torch.from_numpy(cover)]
    if len(at):
        lab = sample_nearest(sample["labels"][0], at, 0, mask=mask, reach=2.0)
        labels[cover] = lab.reshape(-1).numpy().astype(np.uint8)
    img = None
    if image:
        vol = sample["image"]
        frames = vol.shape[0]
        img = np.full((n, frames), np.nan, np.float32)
        if len(at):
            vals = sample_linear(vol.permute(1, 2, 3, 0), at, mask=mask, reach=0)
            img[cover] = vals.reshape(len(at), frames).numpy()
        img = img.reshape(grid.shape + (frames,))
    return Resampled(img, cover.reshape(grid.shape), frac.reshape(grid.shape).astype(np.float32),
                     labels.reshape(grid.shape), frame)


def _read_metrics(subject_dir):
    path = os.path.join(subject_dir, "metrics.json")
    with open(path) as fh:
        m = json.load(fh)
    if not isinstance(m, dict):
        raise ValueError("metrics.json is not a JSON object")
    return m


def load_aligned(subject_dir, grid, sid=None, *, image=True, coords=False) -> dict:
    """One subject folder as a sample dict resampled onto ``grid`` (what
    :class:`torch_flatten.data.FlattenedCohort` serves with ``grid=``).

    Returns
    -------
    dict with ``id``; ``image`` (C, X, Y, Z) float32, 0 outside ``mask`` (when
    ``image``); ``mask`` (1, X, Y, Z) bool; ``labels`` (1, X, Y, Z) int64; ``affine``
    (4, 4) float64 = ``grid.affine`` (voxel index -> frame coordinates); ``to_template``
    (4, 4) float64 (frame coordinates -> this subject's template mm); ``frame`` (str);
    with ``coords``: ``coords`` (3, X0, Y0, Z0) float32, the subject's coords.nii.gz
    converted to frame coordinates (NaN outside its mask), and ``coords_affine``.
    """
    import torch

    from .data import SAMPLE_FILES, SampleReadError, load_sample

    sid = sid if sid is not None else os.path.basename(os.path.normpath(subject_dir))
    s = load_sample(subject_dir, sid, image=image, coords=coords)
    try:
        h = _read_metrics(subject_dir).get("h_mm")
    except (OSError, ValueError) as exc:
        raise SampleReadError(os.path.join(subject_dir, "metrics.json"),
                              f"subject {sid!r}: cannot read metrics.json ({exc})") from None
    try:
        fr = subject_frame(s["mask"][0].numpy(), s["affine"].numpy(), h, grid.frame)
    except ValueError as exc:
        raise InputError(subject_dir, f"subject {sid!r}: {exc}") from None
    r = resample_subject(s, fr, grid, image=image)
    out = {"id": sid}
    if image:
        img = np.nan_to_num(np.moveaxis(r.image, 3, 0), nan=0.0)
        out["image"] = torch.from_numpy(np.ascontiguousarray(img, np.float32))
    out["mask"] = torch.from_numpy(np.ascontiguousarray(r.mask[None]))
    out["labels"] = torch.from_numpy(r.labels[None].astype(np.int64))
    out["affine"] = torch.from_numpy(grid.affine.copy())
    out["to_template"] = torch.from_numpy(fr.to_template)
    out["frame"] = grid.frame
    if coords:
        inv = np.linalg.inv(fr.to_template)
        c = s["coords"].numpy().astype(np.float64)
        c = np.einsum("ij,j...->i...", inv[:3, :3], c) + inv[:3, 3].reshape(3, 1, 1, 1)
        out["coords"] = torch.from_numpy(c.astype(np.float32))
        out["coords_affine"] = s["coords_affine"]
    return out


# ---------------------------------------------------------------------------------------
# Which subjects
# ---------------------------------------------------------------------------------------
@dataclass
class AtlasSubject:
    """A subject used in the atlas (``stack[index]``).

    ``spacing_mm``: its template voxel size; ``frames``: T (1 for a 3D image)."""

    id: str
    dir: str
    status: str
    index: int
    frames: int
    spacing_mm: float
    frame: SubjectFrame


@dataclass
class LeftOut:
    """A subject of the cohort that is not in the atlas, and why."""

    id: str
    status: str
    reason: str


def _is_subject_dir(d):
    return os.path.isfile(os.path.join(d, "metrics.json"))


def list_subjects(cohort_out) -> list:
    """The subjects of a cohort output folder: ``[(id, summary status or None, error)]``
    sorted by id: the rows of ``summary.csv``, or without one every sub-folder holding a
    ``metrics.json``.

    Raises
    ------
    InputError : the folder is missing, is a single-subject result, or holds neither.
    """
    from .cohort_summary import csv_unescape

    root = os.path.abspath(os.fspath(cohort_out))
    given = os.fspath(cohort_out)
    if not os.path.isdir(root):
        raise InputError(given, "no such cohort folder" if not os.path.lexists(root)
                         else "not a folder (expected a cohort output folder)")
    summary = os.path.join(root, "summary.csv")
    if os.path.isfile(summary):
        try:
            with open(summary, newline="") as fh:
                rows = list(csv.DictReader(fh))
        except (OSError, ValueError, csv.Error) as exc:
            raise InputError(summary, f"cannot read the cohort summary ({exc})") from None
        if rows and not {"id", "status"} <= set(rows[0]):
            raise InputError(summary, "not a cohort summary (no id and status columns)")
        out = [(csv_unescape(r["id"]), r.get("status") or "", r.get("error") or "")
               for r in rows]
        return sorted(out)
    if os.path.isfile(os.path.join(root, "metrics.json")):
        raise InputError(given, "a single-subject result folder, not a cohort output folder "
                                "(give the folder that holds the subject folders)")
    names = sorted(n for n in os.listdir(root) if not n.startswith(".")
                   and _is_subject_dir(os.path.join(root, n)))
    if not names:
        raise InputError(given, "not a cohort output folder: no summary.csv and no subject "
                                "folders with a metrics.json")
    return [(n, None, "") for n in names]


def _qc_reasons(metrics):
    qc = metrics.get("qc") if isinstance(metrics.get("qc"), dict) else {}
    reasons = [str(r) for r in qc.get("reasons") or []]
    return "; ".join(reasons) if reasons else "no reason recorded"


def _inspect(root, sid, summary_status, error, frame, include_suspect):
    """Pass 1 over a subject: ``(AtlasSubject without index, bbox (2, 3) in frame
    coordinates)`` or a :class:`LeftOut`.  Reads every voxel once (a truncated file is
    found here, not half-way through the statistics)."""
    from .cohort_cache import status_of as _status_of, written
    from .data import SAMPLE_FILES, SampleReadError, load_sample

    if summary_status is not None and not written({"status": summary_status}):
        return LeftOut(sid, summary_status or "unknown",
                       f"{summary_status or 'no status'}" + (f": {error}" if error else ""))
    d = os.path.join(root, sid)
    if os.path.sep in sid or sid in ("", ".", ".."):
        return LeftOut(sid, summary_status or "unknown", "not a subject id")
    missing = [f for f in SAMPLE_FILES if not os.path.isfile(os.path.join(d, f))]
    if missing:
        return LeftOut(sid, summary_status or "unknown",
                       "missing files: " + ", ".join(missing))
    try:
        metrics = _read_metrics(d)
    except (OSError, ValueError) as exc:
        return LeftOut(sid, summary_status or "unknown", f"unreadable metrics.json ({exc})")
    status = _status_of(metrics)
    if summary_status == "suspect":
        status = "suspect"              # either record saying suspect is enough
    if status == "suspect" and not include_suspect:
        return LeftOut(sid, status, f"suspect: {_qc_reasons(metrics)}")
    try:
        s = load_sample(d, sid)
    except SampleReadError as exc:
        return LeftOut(sid, status, f"unreadable: {exc.problem}")
    mask = s["mask"][0].numpy()
    img = s["image"]
    if tuple(img.shape[1:]) != mask.shape or tuple(s["labels"].shape[1:]) != mask.shape:
        return LeftOut(sid, status, f"flat_image {tuple(img.shape[1:])}, flat_labels "
                                    f"{tuple(s['labels'].shape[1:])} and flat_mask "
                                    f"{mask.shape} are not on one grid")
    if not bool(np.isfinite(img.numpy()[:, mask]).all()):
        return LeftOut(sid, status, "non-finite flat_image values inside flat_mask")
    aff = s["affine"].numpy()
    try:
        fr = subject_frame(mask, aff, metrics.get("h_mm"), frame)
    except ValueError as exc:
        return LeftOut(sid, status, str(exc))
    idx = np.argwhere(mask)
    lo, hi = idx.min(0), idx.max(0)
    corners = np.array([[(lo, hi)[(c >> k) & 1][k] for k in range(3)] for c in range(8)],
                       np.float64)
    m = np.linalg.inv(fr.to_template) @ aff
    pts = corners @ m[:3, :3].T + m[:3, 3]
    spacing = float(np.min(np.linalg.norm(aff[:3, :3], axis=0)))
    return (AtlasSubject(sid, d, status, -1, int(img.shape[0]), spacing, fr),
            np.stack([pts.min(0), pts.max(0)]))


def _grid_over(frame, boxes, subjects, spacing):
    """The common grid over the union of ``boxes`` ((2, 3) each) plus one voxel."""
    if spacing is None:
        if frame == "mm":
            sp = np.full(3, min(s.spacing_mm for s in subjects))
        else:
            xy = min(s.spacing_mm / s.frame.radius_mm for s in subjects)
            z = min(s.spacing_mm / s.frame.h_mm for s in subjects)
            sp = np.array([xy, xy, z])
    else:
        sp = np.broadcast_to(np.asarray(spacing, np.float64), (3,)).copy()
    lo = np.min([b[0] for b in boxes], 0)
    hi = np.max([b[1] for b in boxes], 0)
    # Voxel centres on multiples of the spacing, as resample.template_grid: subjects on
    # the same spacing then resample without interpolation.
    lo = (np.floor(lo / sp + 1e-9) - 1) * sp
    hi = (np.ceil(hi / sp - 1e-9) + 1) * sp
    shape = tuple(int(round(x)) + 1 for x in (hi - lo) / sp)
    n = int(np.prod(shape, dtype=np.int64))
    if n > MAX_GRID_VOXELS:
        raise ArgumentError("spacing", f"the common grid would be {shape} = {n} voxels "
                                       f"(more than {MAX_GRID_VOXELS}); choose a coarser "
                                       "spacing")
    aff = np.diag(np.append(sp, 1.0))
    aff[:3, 3] = lo
    return AtlasGrid(frame, shape, aff)


def _check_options(frame, spacing):
    if frame not in FRAMES:
        raise ArgumentError("frame", f"must be one of {', '.join(FRAMES)} (got {frame!r})")
    if spacing is not None:
        sp = np.asarray(spacing, np.float64)
        if sp.ndim > 1 or sp.size not in (1, 3) or not np.all(np.isfinite(sp)) \
                or not np.all(sp > 0):
            raise ArgumentError("spacing", f"must be a finite number > 0, or three (got "
                                           f"{spacing!r})")


def _select(cohort_out, frame, include_suspect, progress):
    root = os.path.abspath(os.fspath(cohort_out))
    rows = list_subjects(cohort_out)
    found, left = [], []
    for sid, status, error in rows:
        r = _inspect(root, sid, status, error, frame, include_suspect)
        if isinstance(r, LeftOut):
            left.append(r)
            _say(progress, f"{sid}: left out ({r.reason})")
        else:
            found.append(r)
    if found:
        # 4D subjects must agree on the frame count: keep the most common one (ties: the
        # smaller count), the others are left out.
        counts = Counter(s.frames for s, _ in found)
        t = min(counts, key=lambda k: (-counts[k], k))
        keep = []
        for s, box in found:
            if s.frames != t:
                left.append(LeftOut(s.id, s.status, f"inconsistent number of frames: "
                                                    f"{s.frames}, the atlas has {t} (the "
                                                    "most common)"))
                _say(progress, f"{s.id}: left out ({left[-1].reason})")
            else:
                keep.append((s, box))
        found = keep
    left.sort(key=lambda r: r.id)
    return found, left


def _say(progress, msg):
    if progress is not None:
        progress(msg)


def common_grid(cohort_out, *, frame="mm", spacing=None, include_suspect=False) -> AtlasGrid:
    """The grid :func:`build_atlas` would use for this cohort (for
    ``FlattenedCohort(root, grid=...)`` without building the atlas)."""
    _check_options(frame, spacing)
    found, _ = _select(cohort_out, frame, include_suspect, None)
    if not found:
        raise InputError(os.fspath(cohort_out), "no usable subject for an atlas")
    return _grid_over(frame, [b for _, b in found], [s for s, _ in found], spacing)


# ---------------------------------------------------------------------------------------
# The atlas
# ---------------------------------------------------------------------------------------
@dataclass
class Atlas:
    """A cohort atlas (module docstring for the conventions).

    Attributes
    ----------
    grid : the common :class:`AtlasGrid`.
    mean : (X, Y, Z) float32 for 3D images, (X, Y, Z, T) for 4D; NaN where count is 0.
    std : the same shape; sample standard deviation (ddof 1), NaN where count < 2.
    count : (X, Y, Z) int32, subjects covering each voxel.
    stack : (S, X, Y, Z) or (S, X, Y, Z, T) float32, subject ``i`` = ``subjects[i]``,
        NaN outside its covered voxels (None with ``keep_stack=False``; a read-only
        ``np.memmap`` with ``stack_path``).
    subjects : the :class:`AtlasSubject` used, sorted by id (= stack order).
    left_out : the :class:`LeftOut` subjects, sorted by id.
    frames : T for 4D images, None for 3D.
    cohort : absolute path of the cohort folder.
    options : ``frame``, ``spacing`` (as given), ``include_suspect``.
    """

    grid: AtlasGrid
    mean: np.ndarray
    std: np.ndarray
    count: np.ndarray
    stack: np.ndarray | None
    subjects: list
    left_out: list
    frames: int | None
    cohort: str
    options: dict = field(default_factory=dict)


def build_atlas(cohort_out, *, frame="mm", spacing=None, grid=None, include_suspect=False,
                keep_stack=True, stack_path=None, progress=None) -> Atlas:
    """Build the atlas of a cohort output folder.

    Parameters
    ----------
    cohort_out : the cohort's ``--out`` folder (``summary.csv`` rows, or without one every
        sub-folder with a ``metrics.json``).
    frame : ``"mm"`` or ``"radius"`` (module docstring).
    spacing : common voxel size, one number or (3,) per axis, in frame units (mm; in the
        ``radius`` frame radii for x, y and h for z).  Default: the finest subject's
        (``mm``: the smallest template spacing; ``radius``: the smallest spacing / radius
        in x, y and spacing / h in z).
    grid : use this :class:`AtlasGrid` (its frame wins over ``frame``; ``spacing`` is
        ignored) instead of one fitted over the subjects' masks plus one voxel.
    include_suspect : also use the subjects the quality check flagged ``suspect``.
    keep_stack : return the per-subject stack (else ``stack`` is None).
    stack_path : write the stack to this ``.npy`` file as it is built (memory-mapped, so
        it is never held in memory) and return it memory-mapped, read-only.
    progress : callable taking one line per subject (e.g. ``print`` to stderr).

    Left out, with the reason (``Atlas.left_out``): subjects that ``failed`` in the
    summary, ``suspect`` ones (unless ``include_suspect``), missing or unreadable files,
    an empty mask, non-finite image values inside the mask, files on different grids, no
    ``h_mm`` (``radius`` frame), and a number of frames other than the most common one.

    Memory: subjects are streamed (read twice: once to check and measure, once to
    resample), so at most one subject's volumes are held at a time, plus the accumulators
    (count int32, mean and M2 float64: 4 + 16 T bytes per common voxel), the resampling
    of one subject (about 100 + 24 T bytes per common voxel, transient) and, with
    ``keep_stack`` and no ``stack_path``, the stack (4 S T bytes per voxel).

    Raises
    ------
    InputError : a missing folder, a folder that is not a cohort output, or no usable
        subject.
    ArgumentError : a bad ``frame``, ``spacing`` or ``grid``.
    """
    from .data import load_sample
    from .outputs import atomic_path

    if grid is not None:
        if not isinstance(grid, AtlasGrid):
            raise ArgumentError("grid", f"must be an AtlasGrid (got {type(grid).__name__})")
        frame = grid.frame
    _check_options(frame, spacing)
    root = os.path.abspath(os.fspath(cohort_out))
    found, left = _select(cohort_out, frame, include_suspect, progress)
    if not found:
        why = "; ".join(f"{r.id}: {r.reason}" for r in left[:5])
        raise InputError(os.fspath(cohort_out), "no usable subject for an atlas"
                         + (f" ({why}{' ...' if len(left) > 5 else ''})" if why else
                            " (the cohort lists no subject)"))
    subjects = [s for s, _ in found]
    for i, s in enumerate(subjects):
        s.index = i
    if grid is None:
        grid = _grid_over(frame, [b for _, b in found], subjects, spacing)
    t = subjects[0].frames
    four_d = _any_4d(subjects)
    tail = (t,) if four_d else ()
    shape = grid.shape + (t,)
    count = np.zeros(grid.shape, np.int32)
    mean = np.zeros(shape, np.float64)
    m2 = np.zeros(shape, np.float64)
    stack = None
    with contextlib.ExitStack() as es:
        if stack_path is not None:
            tmp = es.enter_context(atomic_path(stack_path))
            stack = np.lib.format.open_memmap(tmp, mode="w+", dtype=np.float32,
                                              shape=(len(subjects),) + grid.shape + tail)
        elif keep_stack:
            stack = np.empty((len(subjects),) + grid.shape + tail, np.float32)
        for s in subjects:
            sample = load_sample(s.dir, s.id)
            r = resample_subject(sample, s.frame, grid)
            del sample
            m = r.mask
            x = r.image[m].astype(np.float64)            # (covered, T)
            count[m] += 1
            n = count[m][:, None].astype(np.float64)
            delta = x - mean[m]
            mean[m] += delta / n
            m2[m] += delta * (x - mean[m])
            if stack is not None:
                stack[s.index] = r.image if four_d else r.image[..., 0]
            _say(progress, f"[{s.index + 1}/{len(subjects)}] {s.id}: resampled, "
                           f"{int(m.sum())} common voxels covered")
        if stack_path is not None:
            stack.flush()
            del stack
    if stack_path is not None:
        stack = np.load(os.fspath(stack_path), mmap_mode="r")
    with np.errstate(invalid="ignore", divide="ignore"):
        c = count[..., None].astype(np.float64)
        mean_out = np.where(c > 0, mean, np.nan).astype(np.float32)
        std_out = np.where(c > STD_DDOF, np.sqrt(np.maximum(m2, 0) / (c - STD_DDOF)),
                           np.nan).astype(np.float32)
    if not four_d:
        mean_out, std_out = mean_out[..., 0], std_out[..., 0]
    return Atlas(grid, mean_out, std_out, count, stack if keep_stack or stack_path else None,
                 subjects, left, t if four_d else None, root,
                 {"frame": frame, "spacing": spacing, "include_suspect": bool(include_suspect)})


def _any_4d(subjects):
    """Are the images 4D?  (A 4D image with one frame counts as 4D.)"""
    import nibabel as nib

    return len(nib.load(os.path.join(subjects[0].dir, "flat_image.nii.gz")).shape) == 4


# ---------------------------------------------------------------------------------------
# Writing an atlas folder
# ---------------------------------------------------------------------------------------
def check_atlas_dir(out_dir, force=False, cohort=None):
    """Check, before any work, that ``out_dir`` can receive an atlas: absent or empty,
    or with ``force`` a previous atlas (its ``atlas.json`` carries the torch_flatten
    marker of kind ``atlas`` and it holds nothing but :data:`ATLAS_FILES`); never a
    folder that is or holds the cohort or the current working directory
    (:func:`torch_flatten.outputs.check_output_dir` with :data:`ATLAS_OUTPUT`).

    Raises
    ------
    OutputDirError : naming ``out_dir`` as given and what is in the way.
    """
    outputs.check_output_dir(out_dir, force, {"cohort": cohort}, ATLAS_OUTPUT)


def staged_atlas_dir(out_dir, force=False, cohort=None):
    """A hidden staging folder beside ``out_dir`` that replaces it on success
    (:func:`torch_flatten.outputs.staged_output_dir` with :data:`ATLAS_OUTPUT`): on
    failure ``out_dir`` is left as it was and a failed write raises
    :class:`~torch_flatten.outputs.OutputWriteError` naming the file."""
    return outputs.staged_output_dir(out_dir, force, {"cohort": cohort}, ATLAS_OUTPUT)


SUBJECT_COLUMNS = ("id", "used", "stack_index", "status", "reason", "frames", "spacing_mm",
                   "h_mm", "radius_mm", "centre_x_mm", "centre_y_mm")


def _subject_rows(atlas):
    rows = []
    for s in atlas.subjects:
        rows.append({"id": s.id, "used": 1, "stack_index": s.index, "status": s.status,
                     "reason": "", "frames": s.frames, "spacing_mm": s.spacing_mm,
                     "h_mm": s.frame.h_mm, "radius_mm": s.frame.radius_mm,
                     "centre_x_mm": s.frame.centre_mm[0],
                     "centre_y_mm": s.frame.centre_mm[1]})
    for r in atlas.left_out:
        rows.append({"id": r.id, "used": 0, "stack_index": "", "status": r.status,
                     "reason": r.reason, "frames": "", "spacing_mm": "", "h_mm": "",
                     "radius_mm": "", "centre_x_mm": "", "centre_y_mm": ""})
    return sorted(rows, key=lambda r: r["id"])


def _versions():
    import nibabel
    import torch

    from . import __version__
    return {"torch_flatten": __version__, "numpy": np.__version__,
            "nibabel": nibabel.__version__, "torch": torch.__version__}


def _atlas_json(atlas):
    from .outputs import result_marker

    rows = _subject_rows(atlas)
    return {
        "torch_flatten": result_marker("atlas"),
        "cohort": atlas.cohort,
        "options": {"frame": atlas.grid.frame,
                    "spacing": (None if atlas.options.get("spacing") is None
                                else np.atleast_1d(atlas.options["spacing"]).tolist()),
                    "include_suspect": atlas.options.get("include_suspect", False)},
        "grid": atlas.grid.to_json(),
        "n_used": len(atlas.subjects), "n_left_out": len(atlas.left_out),
        "frames": atlas.frames,
        "cover_fraction": COVER, "std_ddof": STD_DDOF,
        "stack": {"file": "stack.npy",
                  "shape": [len(atlas.subjects)] + list(atlas.grid.shape)
                  + ([atlas.frames] if atlas.frames else []),
                  "ids": [s.id for s in atlas.subjects]},
        "subjects": [{k: r[k] for k in SUBJECT_COLUMNS if k not in ("used", "reason")}
                     for r in rows if r["used"]],
        "left_out": [{"id": r.id, "status": r.status, "reason": r.reason}
                     for r in atlas.left_out],
        "versions": _versions(),
    }


def _write_files(atlas, folder, stack_written=False, picture=True):
    """Every file of :data:`ATLAS_FILES` into ``folder``; returns their paths."""
    from .cohort_summary import csv_escape
    from .outputs import atomic_path, write_json, write_nifti

    p = {n: os.path.join(folder, n) for n in ATLAS_FILES}
    aff = atlas.grid.affine
    write_nifti(p["mean.nii.gz"], atlas.mean, aff)
    write_nifti(p["std.nii.gz"], atlas.std, aff)
    write_nifti(p["count.nii.gz"], atlas.count, aff, dtype=np.int16
                if len(atlas.subjects) < 32768 else np.int32)
    if not stack_written:
        if atlas.stack is None:
            raise ArgumentError("atlas", "has no stack (built with keep_stack=False)")
        with atomic_path(p["stack.npy"]) as tmp:
            np.save(tmp, np.asarray(atlas.stack, np.float32))
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=list(SUBJECT_COLUMNS), lineterminator="\n")
    w.writeheader()
    for r in _subject_rows(atlas):
        w.writerow({k: (csv_escape(v) if isinstance(v, str) else
                        (f"{v:.6g}" if isinstance(v, float) else v)) for k, v in r.items()})
    with atomic_path(p["subjects.csv"]) as tmp:
        with open(tmp, "w", newline="") as fh:
            fh.write(buf.getvalue())
    write_json(p["atlas.json"], _atlas_json(atlas))
    if picture:
        write_picture(p["atlas.png"], atlas)
    else:
        del p["atlas.png"]
    return p


def write_atlas(atlas, out_dir, *, force=False, picture=True) -> dict:
    """Write ``atlas`` as a folder (docs/atlas.md): mean/std/count ``.nii.gz``,
    ``stack.npy``, ``subjects.csv``, ``atlas.json`` and ``atlas.png``; staged and renamed
    into place, replacing only a previous atlas and only with ``force``.  Returns
    ``{file name: path}``."""
    with staged_atlas_dir(out_dir, force, atlas.cohort) as stage:
        _write_files(atlas, stage, picture=picture)
    out = os.path.abspath(os.fspath(out_dir))
    return {n: os.path.join(out, n) for n in ATLAS_FILES
            if picture or n != "atlas.png"}


PICTURE_DPI = 80


def write_picture(path, atlas):
    """``atlas.png``: the mean, std and count maps in the plane z = 0 (mid-height) and in
    the x-z section through y = 0 (first frame of a 4D atlas)."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    from .outputs import atomic_path

    g = atlas.grid
    aff = g.affine
    sp = g.spacing
    mean = atlas.mean if atlas.frames is None else atlas.mean[..., 0]
    std = atlas.std if atlas.frames is None else atlas.std[..., 0]
    cnt = atlas.count.astype(np.float32)

    def index(axis, value):
        return int(np.clip(round((value - aff[axis, 3]) / aff[axis, axis]), 0,
                           g.shape[axis] - 1))

    k, j = index(2, 0.0), index(1, 0.0)
    # x across, y up, as in preview.png (superior up in the default frame).
    ext_xy = [aff[0, 3] - sp[0] / 2, aff[0, 3] + sp[0] * (g.shape[0] - 0.5),
              aff[1, 3] - sp[1] / 2, aff[1, 3] + sp[1] * (g.shape[1] - 0.5)]
    ext_xz = [aff[0, 3] - sp[0] / 2, aff[0, 3] + sp[0] * (g.shape[0] - 0.5),
              aff[2, 3] - sp[2] / 2, aff[2, 3] + sp[2] * (g.shape[2] - 0.5)]
    u = "mm" if g.frame == "mm" else "radii"
    uz = "mm" if g.frame == "mm" else "h"
    fig, axes = plt.subplots(2, 3, figsize=(13, 7.5), layout="constrained")
    finite = np.isfinite(mean)
    vmin, vmax = (np.percentile(mean[finite], [1, 99]) if finite.any() else (0.0, 1.0))
    smax = float(np.nanpercentile(std, 99)) if np.isfinite(std).any() else 1.0
    specs = [("mean", mean, "viridis", vmin, vmax), ("std (ddof 1)", std, "magma", 0.0,
                                                     smax or 1.0),
             ("count", np.where(cnt > 0, cnt, np.nan), "cividis", 0.0,
              float(max(len(atlas.subjects), 1)))]
    z_mm = aff[2, 3] + k * aff[2, 2]
    y_mm = aff[1, 3] + j * aff[1, 1]
    for col, (name, vol, cmap, lo, hi) in enumerate(specs):
        ax = axes[0, col]
        im = ax.imshow(vol[:, :, k].T, origin="lower", cmap=cmap, vmin=lo, vmax=hi,
                       extent=ext_xy, interpolation="nearest")
        ax.set_title(f"{name}, z = {z_mm:+.2f} {uz}", fontsize=10)
        ax.set_xlabel(f"x ({u})")
        ax.set_ylabel(f"y ({u})")
        ax.set_aspect("equal")
        ax = axes[1, col]
        im = ax.imshow(vol[:, j, :].T, origin="lower", cmap=cmap, vmin=lo, vmax=hi,
                       extent=ext_xz, interpolation="nearest")
        ax.set_title(f"{name}, x-z section at y = {y_mm:+.2f} {u}", fontsize=10)
        ax.set_xlabel(f"x ({u})")
        ax.set_ylabel(f"z ({uz})")
        ax.set_aspect("auto")
        fig.colorbar(im, ax=list(axes[:, col]), fraction=0.046, pad=0.04)
    frames = "" if atlas.frames is None else f", frame 1 of {atlas.frames}"
    fig.suptitle(f"atlas of {len(atlas.subjects)} subjects ({g.frame} frame{frames}); "
                 f"{len(atlas.left_out)} left out")
    try:
        with atomic_path(path) as tmp:
            fig.savefig(tmp, dpi=PICTURE_DPI, format="png")
    finally:
        plt.close(fig)
