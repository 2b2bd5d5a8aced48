"""Which subjects a cohort has: folder discovery, CSV manifests, subject ids, sharding
by rank, and the check that an output folder never overwrites an input.

A listing that cannot be used raises :class:`ListingError` (the cohort command's exit
status 2) naming the folder, file or manifest line at fault.  Ids are checked, never
rewritten (:func:`sanitize_id`).
"""
from __future__ import annotations

import csv
import math
import os
import re
from dataclasses import dataclass, field, fields

__all__ = ["Subject", "ListingError", "OPTIONAL_INPUTS", "discover", "discover_folder",
           "read_manifest", "parse_landmark", "sanitize_id", "shard", "check_layout", "STATE_DIR",
           "MESH_CACHE", "RESERVED"]

ID_RE = re.compile(r"^[A-Za-z0-9._-]+$")
MAX_ID_LEN = 128
# Names in the output folder that a subject folder must never take.
RESERVED = {"summary.csv", "summary.json", "report.png", "report.md"}
# The cohort's own folders inside the output folder: rank records, the mesh cache.
STATE_DIR = ".cohort"
MESH_CACHE = ".mesh_cache"
NIFTI_SUFFIXES = (".nii.gz", ".nii")


class ListingError(ValueError):
    """The input listing (folder or manifest) cannot be used: exit status 2."""


@dataclass
class Subject:
    """One subject of a cohort: a sanitised ``id``, its segmentation and optional inputs.

    Optional per-subject input files are keyword fields after ``seg`` marked
    ``metadata={"file": True}`` with a default of None (``image`` today);
    :func:`read_manifest` fills each from the manifest column of the same name
    (:data:`OPTIONAL_INPUTS`) and :func:`check_layout` guards it like the segmentation.
    ``landmark`` fixes the flat map's in-plane rotation (docs/frame.md): a world-mm point
    ``(x, y, z)``, or the path of a NIfTI mask whose centroid is the point (then also an
    input file).
    """

    id: str
    seg: str
    image: str | None = field(default=None, metadata={"file": True})
    landmark: tuple | str | None = None

    def input_paths(self) -> list:
        """The subject's input files: the segmentation, then the optional inputs given."""
        paths = [self.seg] + [p for p in (getattr(self, n) for n in OPTIONAL_INPUTS)
                              if p is not None]
        return paths + ([self.landmark] if isinstance(self.landmark, str) else [])


# Optional input file columns of a manifest: the fields of Subject marked as files.
OPTIONAL_INPUTS = tuple(f.name for f in fields(Subject) if f.metadata.get("file"))
_POINT_SEP = re.compile(r"[,;\s]+")


def parse_landmark(text, base, where):
    """A manifest ``landmark`` cell: ``x,y,z`` (or separated by ``;`` or spaces) in world
    mm gives a (3,) tuple of floats; anything else is a NIfTI mask path (relative to
    ``base``).  Empty: None.  Raises :class:`ListingError` naming ``where`` for a cell of
    numbers that is not three finite ones."""
    text = (text or "").strip()
    if not text:
        return None
    parts = [p for p in _POINT_SEP.split(text) if p]
    try:
        nums = [float(p) for p in parts]
    except ValueError:
        return os.path.normpath(text if os.path.isabs(text) else os.path.join(base, text))
    if len(nums) != 3 or not all(map(math.isfinite, nums)):
        raise ListingError(f"{where}: landmark {text!r} must be three finite numbers "
                           "x,y,z (world mm) or the path of a landmark mask")
    return tuple(nums)


def sanitize_id(raw, where="manifest") -> str:
    """Check a subject id: only ``[A-Za-z0-9._-]``, not empty, no ``..``, not starting
    with ``.`` (hidden / state folders), at most 128 characters, not a reserved output
    name.  Raises :class:`ListingError` naming ``where``; ids are never rewritten (a
    silently changed id could collide or surprise), only accepted or refused."""
    sid = "" if raw is None else str(raw).strip()
    if not sid:
        raise ListingError(f"{where}: empty subject id")
    if not ID_RE.match(sid):
        raise ListingError(f"{where}: subject id {sid!r} has characters outside "
                           "[A-Za-z0-9._-] (ids name output folders)")
    if ".." in sid or sid.startswith("."):
        raise ListingError(f"{where}: subject id {sid!r} must not contain '..' or start "
                           "with '.'")
    if len(sid) > MAX_ID_LEN:
        raise ListingError(f"{where}: subject id {sid[:20]!r}... is longer than "
                           f"{MAX_ID_LEN} characters")
    if sid.lower() in RESERVED:
        raise ListingError(f"{where}: subject id {sid!r} is a reserved output name")
    return sid


def _check_unique(subjects, where):
    seen = {}
    for s in subjects:
        key = s.id.lower()          # case-insensitive file systems (macOS, Windows)
        if key in seen:
            raise ListingError(f"{where}: subject id {s.id!r} appears twice (also as "
                               f"{seen[key]!r}; ids must be unique, ignoring case)")
        seen[key] = s.id
    return subjects


def _strip_nifti(name):
    for suf in NIFTI_SUFFIXES:
        if name.endswith(suf):
            return name[: -len(suf)]
    return None


def _find_nifti(folder, stem):
    for suf in NIFTI_SUFFIXES:
        p = os.path.join(folder, stem + suf)
        if os.path.isfile(p):
            return p
    return None


def discover_folder(folder) -> list:
    """Subjects of a folder, by the naming rule:

    * ``<id>_seg.nii.gz`` (or ``.nii``) with an optional ``<id>_image.nii.gz`` (or
      ``.nii``) beside it, and/or
    * one sub-folder per subject, named ``<id>``, holding ``seg.nii.gz`` (or ``seg.nii``)
      and optionally ``image.nii.gz`` (or ``image.nii``).

    Other files (``manifest.csv``, ``*_truth.npz``, ...) and sub-folders without a
    ``seg`` file are ignored.  Sorted by id.
    """
    folder = os.path.abspath(os.fspath(folder))
    subjects = []
    for name in sorted(os.listdir(folder)):
        path = os.path.join(folder, name)
        if name.startswith("."):
            continue
        if os.path.isdir(path):
            seg = _find_nifti(path, "seg")
            if seg is not None:
                sid = sanitize_id(name, f"{folder}: sub-folder")
                subjects.append(Subject(sid, seg, _find_nifti(path, "image")))
            continue
        stem = _strip_nifti(name)
        if stem is None or not stem.endswith("_seg"):
            continue
        sid = sanitize_id(stem[: -len("_seg")], f"{path}")
        if any(s.id == sid and os.path.dirname(s.seg) == folder for s in subjects):
            raise ListingError(f"{folder}: subject {sid!r} has both a .nii and a .nii.gz "
                               "segmentation")
        subjects.append(Subject(sid, path, _find_nifti(folder, sid + "_image")))
    if not subjects:
        raise ListingError(f"{folder}: no subjects found (expected <id>_seg.nii.gz files "
                           "or sub-folders holding seg.nii.gz)")
    return sorted(_check_unique(subjects, folder), key=lambda s: s.id)


def read_manifest(path) -> list:
    """Subjects of a CSV manifest with columns ``id,seg[,image][,landmark]`` (others
    ignored).

    Relative paths are relative to the CSV's folder; an empty ``image`` (or other
    optional input column, :data:`OPTIONAL_INPUTS`) means none.  ``landmark``: see
    :func:`parse_landmark` (``"x,y,z"`` in world mm, quoted in the CSV, or a mask path).
    Missing files are *not* refused here: such a subject fails on its own and the rest
    of the cohort runs.
    """
    path = os.path.abspath(os.fspath(path))
    base = os.path.dirname(path)
    try:
        with open(path, newline="", encoding="utf-8-sig") as fh:
            rows = list(csv.DictReader(fh))
            fields = [f.strip().lower() for f in (rows and list(rows[0]) or [])]
    except (OSError, UnicodeDecodeError, csv.Error) as exc:
        raise ListingError(f"{path}: cannot read the manifest ({exc})") from None
    if not rows:
        raise ListingError(f"{path}: manifest has no rows (need a header 'id,seg,image' "
                           "and one row per subject)")
    if "id" not in fields or "seg" not in fields:
        raise ListingError(f"{path}: manifest needs columns 'id' and 'seg' (has "
                           f"{fields})")
    subjects = []
    for i, row in enumerate(rows, start=2):
        row = {(k or "").strip().lower(): (v or "").strip() if isinstance(v, str) else v
               for k, v in row.items()}
        where = f"{path}, line {i}"
        sid = sanitize_id(row.get("id"), where)
        seg = row.get("seg") or ""
        if not seg:
            raise ListingError(f"{where}: empty 'seg' for subject {sid!r}")
        res = lambda p: os.path.normpath(p if os.path.isabs(p) else os.path.join(base, p))  # noqa: E731
        optional = {name: res(row[name]) if row.get(name) else None
                    for name in OPTIONAL_INPUTS}
        subjects.append(Subject(sid, res(seg), **optional,
                                landmark=parse_landmark(row.get("landmark"), base, where)))
    return sorted(_check_unique(subjects, path), key=lambda s: s.id)


def discover(input_path) -> list:
    """Subjects of a folder (:func:`discover_folder`) or CSV manifest
    (:func:`read_manifest`), sorted by id.  Raises :class:`ListingError`."""
    p = os.fspath(input_path)
    if os.path.isdir(p):
        return discover_folder(p)
    if os.path.isfile(p):
        if not p.lower().endswith((".csv", ".tsv", ".txt")):
            raise ListingError(f"{p}: INPUT must be a folder or a .csv manifest")
        return read_manifest(p)
    raise ListingError(f"{p}: no such folder or manifest")


def shard(subjects, rank=0, world_size=1) -> list:
    """This rank's subjects: sort by id, subject ``i`` goes to rank ``i % world_size``.
    Every subject lands on exactly one rank."""
    if not 0 <= rank < world_size:
        raise ValueError(f"rank {rank} outside world of {world_size}")
    ordered = sorted(subjects, key=lambda s: s.id)
    return ordered[rank::world_size]


def check_layout(subjects, out):
    """Refuse an output folder that holds or would overwrite inputs: no input may lie
    inside ``<out>/<id>`` (of any subject) or the cohort's state folders."""
    out = os.path.realpath(out)
    guarded = {os.path.join(out, s.id) for s in subjects} | {
        os.path.join(out, STATE_DIR), os.path.join(out, MESH_CACHE)}
    for s in subjects:
        for p in s.input_paths():
            rp = os.path.realpath(p)
            for g in guarded:
                if rp == g or rp.startswith(g + os.sep):
                    raise ListingError(f"{p}: input lies inside the output folder's subject "
                                       f"folder {g}; choose another --out (inputs are never "
                                       "overwritten)")
            if rp in {os.path.join(out, n) for n in RESERVED}:
                raise ListingError(f"{p}: input would be overwritten by the cohort summary")
