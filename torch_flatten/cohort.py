"""Flatten a whole cohort: discovery, sharding, scheduling, resume, summary, report.

Command line (``scripts/flatten_cohort.py``, see :func:`build_parser` and docs/cohort.md)::

    python scripts/flatten_cohort.py [INPUT] [--out DIR] [--device cpu|cuda] [--workers N]
        [--batch-size B] [--no-resume] [--lam L] [--tets N] [--label N] [--voxel-size MM]
        [--h MM] [--threshold T] [--max-iter N] [--tol T] [--method M] [--no-preview]
        [--swap-sides IDS] [--demo-dir DIR] [--dist-timeout S] [--quiet]

INPUT is a folder or a CSV manifest (:func:`discover`); without INPUT a small demo cohort
of phantoms is generated and flattened.  Under ``torchrun`` the sorted subject list is
sharded by rank (subject ``i`` goes to rank ``i % WORLD_SIZE``) and rank 0 writes the
merged summary after a barrier.

How the work is laid out (one rank)
-----------------------------------
* CPU-bound stages (load, mask, meshing) run in a process pool of ``--workers``
  spawned processes (:func:`torch_flatten.pipeline.prepare_subject`), each with one torch
  / BLAS thread.  Meshes are cached in ``<out>/.mesh_cache/`` keyed by the segmentation's
  content hash, label and target tet count: fTetWild is not reproducible, the cache makes
  reruns and resumed runs use the same mesh.
* The rank's sorted subjects are cut into fixed batches of ``--batch-size``; each batch is
  solved by one :func:`torch_flatten.flatten_batch` run on the device while the pool meshes
  the next ones, then every subject is resampled (on the device) and written
  (:func:`torch_flatten.pipeline.finish_subject`, staged folder renamed into place).
  Batches are fixed by position so that a resumed run solves exactly the same batches as
  an uninterrupted one (a batched solve differs from a single one at rounding level).
* Resume: a subject folder counts as done when every output of docs/outputs.md is present, its
  metrics.json parses and its ``cohort`` record matches the inputs' content hash and the
  result-affecting options; anything else is redone.

Exit status: 0 all subjects ok, 1 some failed, 3 none failed but some were flagged
``suspect`` by the quality check (written; status and reasons in the summary), 2 bad usage
or input listing, 130 interrupted (SIGINT; what was done is written and kept).
"""
from __future__ import annotations

import argparse
import contextlib
import csv
import functools
import gzip
import hashlib
import io
import json
import math
import os
import re
import signal
import sys
import time
import traceback
from dataclasses import dataclass, field

from .errors import InputError

__all__ = ["Subject", "ListingError", "discover", "discover_folder", "read_manifest",
           "sanitize_id", "shard", "content_sha256", "subject_hashes", "CohortOptions",
           "subject_status", "run_cohort", "write_summary", "write_report", "build_parser",
           "main", "EXIT_OK", "EXIT_FAILED", "EXIT_USAGE", "EXIT_INTERRUPTED",
           "SUMMARY_COLUMNS", "reconcile", "clean_stale_staging", "csv_escape",
           "csv_unescape"]

EXIT_OK, EXIT_FAILED, EXIT_USAGE, EXIT_SUSPECT, EXIT_INTERRUPTED = 0, 1, 2, 3, 130
PROG = "flatten_cohort"
ID_RE = re.compile(r"^[A-Za-z0-9._-]+$")
MAX_ID_LEN = 128
# Names in the output folder that a subject folder must never take.
RESERVED = {"summary.csv", "summary.json", "report.png", "report.md"}
STATE_DIR = ".cohort"
MESH_CACHE = ".mesh_cache"
NIFTI_SUFFIXES = (".nii.gz", ".nii")
SUMMARY_COLUMNS = ("id", "status", "error", "template_distance_median_vox",
                   "template_distance_p95_vox", "distortion_above_min", "flipped_tets",
                   "iterations", "converged", "n_tets", "h_mm", "reused", "rank", "batch",
                   "seconds_load", "seconds_mask", "seconds_surface", "seconds_tets",
                   "seconds_labels", "seconds_solve", "seconds_resample", "seconds_write",
                   "seconds_total", "out_dir", "warnings")     # new columns go last
NOT_RUN = "not run (interrupted)"
STAGE_COLUMNS = ("load", "mask", "surface", "tets", "labels", "solve", "resample", "write")


class ListingError(ValueError):
    """The input listing (folder or manifest) cannot be used: exit status 2."""


@dataclass
class Subject:
    """One subject of a cohort: a sanitised ``id``, its segmentation and optional image."""

    id: str
    seg: str
    image: str | None = None


# ---------------------------------------------------------------------------------------
# Discovery
# ---------------------------------------------------------------------------------------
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
    """Subjects of a CSV manifest with columns ``id,seg[,image]`` (others ignored).

    Relative paths are relative to the CSV's folder; an empty ``image`` means none.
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
        image = row.get("image") or None
        res = lambda p: os.path.normpath(p if os.path.isabs(p) else os.path.join(base, p))  # noqa: E731
        subjects.append(Subject(sid, res(seg), res(image) if image else None))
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
        for p in (s.seg, s.image):
            if p is None:
                continue
            rp = os.path.realpath(p)
            for g in guarded:
                if rp == g or rp.startswith(g + os.sep):
                    raise ListingError(f"{p}: input lies inside the output folder's subject "
                                       f"folder {g}; choose another --out (inputs are never "
                                       "overwritten)")
            if rp in {os.path.join(out, n) for n in RESERVED}:
                raise ListingError(f"{p}: input would be overwritten by the cohort summary")


# ---------------------------------------------------------------------------------------
# Content hashes and options
# ---------------------------------------------------------------------------------------
def content_sha256(path, chunk=1 << 20) -> str:
    """sha256 of a file's *content*: gzip files are hashed decompressed, so the same
    volume written twice (gzip headers carry a time stamp) has the same hash."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        magic = fh.read(2)
        fh.seek(0)
        src = gzip.GzipFile(fileobj=fh, mode="rb") if magic == b"\x1f\x8b" else fh
        try:
            while True:
                b = src.read(chunk)
                if not b:
                    break
                h.update(b)
        except (OSError, EOFError, gzip.BadGzipFile) as exc:
            raise OSError(f"{path}: cannot read ({type(exc).__name__}: {exc})") from None
    return h.hexdigest()


def subject_hashes(subject) -> dict:
    """``{"seg", "image", "input"}`` content hashes (``input`` covers both)."""
    for p, what in ((subject.seg, "segmentation"), (subject.image, "image")):
        if p is not None and not os.path.isfile(p):
            raise FileNotFoundError(f"{p}: {what} file does not exist")
    seg = content_sha256(subject.seg)
    img = content_sha256(subject.image) if subject.image else None
    key = hashlib.sha256(f"seg:{seg};image:{img}".encode()).hexdigest()
    return {"seg": seg, "image": img, "input": key}


# Modules that do not change a subject's outputs: editing them keeps finished subjects.
_NOT_OUTPUT_CODE = frozenset({"cli.py", "cohort.py", "data.py", "__main__.py"})


@functools.lru_cache(maxsize=None)
def code_fingerprint(package_dir=None) -> str:
    """sha256 of the package's Python sources that shape a subject's outputs (everything
    but the CLI, cohort and Dataset modules), so that resume redoes subjects after a
    change of the solver, the labelling or the resampling even without a version bump."""
    root = package_dir or os.path.dirname(os.path.abspath(__file__))
    h = hashlib.sha256()
    for name in sorted(os.listdir(root)):
        if name.endswith(".py") and name not in _NOT_OUTPUT_CODE:
            with open(os.path.join(root, name), "rb") as fh:
                h.update(name.encode() + b"\0" + hashlib.sha256(fh.read()).digest())
    return h.hexdigest()


@dataclass
class CohortOptions:
    """Per-subject flattening options shared by a cohort (as :func:`flatten_subject`)."""

    lam: float = 1.0
    target_tets: int = 6500
    label: int | None = None
    voxel_size: float | None = None
    h: float | None = None
    solver_options: dict = field(default_factory=dict)
    preview: bool = True
    # A probability-map segmentation is binarised at this value (None: a label map).
    threshold: float | None = None
    mesher: str = "lattice"
    # Ids whose fetal/maternal labels are exchanged (an ambiguous side vote turned over).
    # Per subject, so it is checked per subject on resume, not part of result_key.
    swap_sides: frozenset = frozenset()

    def result_key(self) -> dict:
        """Options that change every subject's outputs (not device / workers / batch
        size, which change results only at rounding level; not ``swap_sides``)."""
        from . import __version__
        return {"lam": float(self.lam), "target_tets": int(self.target_tets),
                "label": self.label, "voxel_size": self.voxel_size, "h": self.h,
                "solver_options": {k: self.solver_options[k]
                                   for k in sorted(self.solver_options)},
                "preview": bool(self.preview), "torch_flatten": __version__,
                "mesher": self.mesher,
                "code": code_fingerprint(),
                # Only when set, so results made without a threshold stay valid.
                **({"threshold": float(self.threshold)} if self.threshold is not None
                   else {})}

    def result_hash(self) -> str:
        return hashlib.sha256(json.dumps(self.result_key(), sort_keys=True,
                                         default=str).encode()).hexdigest()


def mesh_cache_path(out, hashes, options) -> str:
    """``<out>/.mesh_cache/<seg sha256>-l<label>-t<tets>-m<mesher>[-p<threshold>].npz``:
    the mesh depends on the segmentation's content, the label, the tet target, the
    mesher and the threshold that binarises a probability map only."""
    lab = "any" if options.label is None else str(int(options.label))
    thr = "" if options.threshold is None else f"-p{float(options.threshold)!r}"
    return os.path.join(out, MESH_CACHE,
                        f"{hashes['seg']}-l{lab}-t{int(options.target_tets)}"
                        f"-m{options.mesher}{thr}.npz")


def subject_status(subject_dir, hashes, options, swap=False):
    """``(done, reason, metrics)``: is ``subject_dir`` a complete result for these inputs
    and options?  Complete: every output file (docs/outputs.md) present and non-empty,
    metrics.json parses, its ``cohort`` record has the same input hash and options
    hash, and its sides were swapped iff ``swap``."""
    from .pipeline import OUTPUT_FILES

    if os.path.islink(subject_dir):
        return False, "subject folder is a symbolic link", None
    if not os.path.isdir(subject_dir):
        return False, "no output yet", None
    want = [f for f in OUTPUT_FILES
            if options.preview or f not in ("preview.png", "sides.png")]
    missing = [f for f in want if not os.path.isfile(os.path.join(subject_dir, f))
               or os.path.getsize(os.path.join(subject_dir, f)) == 0]
    if missing:
        return False, f"incomplete (missing {', '.join(missing)})", None
    try:
        with open(os.path.join(subject_dir, "metrics.json")) as fh:
            metrics = json.load(fh)
    except (OSError, ValueError) as exc:
        return False, f"metrics.json unreadable ({exc})", None
    rec = metrics.get("cohort") if isinstance(metrics, dict) else None
    if not isinstance(rec, dict):
        return False, "not written by a cohort run", None
    if rec.get("input_sha256") != hashes["input"]:
        return False, "inputs changed", None
    if rec.get("options_sha256") != options.result_hash():
        return False, "options changed", None
    if bool(rec.get("swap_sides", False)) != bool(swap):
        return False, "side swap changed", None
    return True, "done", metrics


# ---------------------------------------------------------------------------------------
# Worker side (spawned pool processes)
# ---------------------------------------------------------------------------------------
def _worker_init():
    """Pool worker: one thread for torch / BLAS (the pool is the parallelism), ignore
    SIGINT (the parent decides how to stop)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    _die_with_parent()
    try:
        import torch
        torch.set_num_threads(1)
    except Exception:  # pragma: no cover
        pass


def _die_with_parent():
    """Linux: end this worker when the parent dies (a SIGKILLed run must not leave
    workers meshing for nobody).  Elsewhere a no-op: workers exit at their next task."""
    if not sys.platform.startswith("linux"):
        return
    try:
        import ctypes
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(1, signal.SIGKILL, 0, 0, 0)        # PR_SET_PDEATHSIG
        if os.getppid() == 1:                          # parent already gone
            os._exit(1)
    except Exception:  # pragma: no cover
        pass


def prepare_task(task):
    """Prepare one subject (load .. tets), with the mesh cache.  Never raises: returns
    ``{"id", "ok", "prepared" | "error", "notes", "seconds"}``.

    A cache entry that cannot be read or used (a bad mesh, one that does not lie on the
    segmentation) counts as a miss: the subject is meshed again, the entry replaced, and
    a note naming the cache file is returned (the runner prints it)."""
    from .mesh_io import load_cached_mesh, load_mesh, save_mesh
    from .pipeline import prepare_subject

    sid, seg, image, opts, cache, fallback_mesh, mesh_options = task
    t0 = time.perf_counter()
    notes = []
    try:
        mesh = None
        info = None
        src = None
        if cache and os.path.isfile(cache):
            try:
                verts, tets, info = load_cached_mesh(cache)
                mesh, src = (verts, tets), "cache"
            except Exception as exc:
                notes.append(f"{cache}: unusable cached mesh ({_describe(exc)}); meshing "
                             "again and replacing it")
                mesh = None
        if mesh is None and fallback_mesh and os.path.isfile(fallback_mesh):
            verts, tets = load_mesh(fallback_mesh)
            mesh, info, src = (verts, tets), {"source": "subject mesh.npz"}, "subject"
        kw = {"threshold": opts.threshold} if opts.threshold is not None else {}

        def prepare(m):
            with warnings_caught():
                return prepare_subject(seg, image, label=opts.label,
                                       target_tets=opts.target_tets, mesh=m, h=opts.h,
                                       mesh_options=mesh_options, keep_image=False,
                                       mesher=opts.mesher, **kw)
        try:
            prep = prepare(mesh)
        except Exception as exc:
            if src != "cache":
                raise
            # The segmentation may be at fault rather than the entry: mesh again, and
            # blame the entry only if that works.
            first = _describe(exc)
            mesh, src = None, None
            prep = prepare(None)
            notes.append(f"{cache}: cached mesh does not fit this subject ({first}); "
                         "meshed again and replaced it")
        if mesh is None:
            info = dict(prep.mesh_info)
            if cache:
                os.makedirs(os.path.dirname(cache), exist_ok=True)
                import numpy as np
                save_mesh(cache, prep.verts, prep.tets,
                                  info=np.array(json.dumps(info)))
            src = "new"
        prep.mesh_info = {**(info or {}), "cache": src,
                          "cache_file": os.path.basename(cache) if cache else None}
        return {"id": sid, "ok": True, "prepared": prep, "notes": notes,
                "seconds": time.perf_counter() - t0}
    except Exception as exc:  # one bad subject never stops the cohort
        return {"id": sid, "ok": False, "error": _describe(exc), "notes": notes,
                "traceback": traceback.format_exc(limit=6),
                "seconds": time.perf_counter() - t0}


@contextlib.contextmanager
def warnings_caught():
    import warnings
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        yield w


def _describe(exc):
    msg = str(exc).strip().replace("\n", " ")
    name = type(exc).__name__
    return msg if name in ("InputError", "OutputDirError") else f"{name}: {msg}"


# ---------------------------------------------------------------------------------------
# Progress
# ---------------------------------------------------------------------------------------
def _fmt_s(s):
    if s is None or not math.isfinite(s):
        return "--:--"
    s = int(round(s))
    return f"{s // 3600}:{s % 3600 // 60:02d}:{s % 60:02d}" if s >= 3600 else f"{s // 60}:{s % 60:02d}"


class Progress:
    """One line per finished subject on stderr with a bar, counts, elapsed and ETA."""

    def __init__(self, total, *, rank=0, world=1, quiet=False, stream=None):
        self.total, self.done, self.ok, self.failed, self.reused = total, 0, 0, 0, 0
        self.suspect = 0
        self.t0 = time.perf_counter()
        self.quiet = quiet
        self.stream = stream or sys.stderr
        self.prefix = f"[rank {rank}/{world}] " if world > 1 else ""
        self.processed = 0

    def note(self, msg):
        if not self.quiet:
            print(f"{self.prefix}{msg}", file=self.stream, flush=True)

    def update(self, rec):
        self.done += 1
        if rec["status"] == "ok":
            self.ok += 1
        elif rec["status"] == "suspect":
            self.suspect += 1
        else:
            self.failed += 1
        if rec.get("reused"):
            self.reused += 1
        else:
            self.processed += 1
        if self.quiet:
            return
        el = time.perf_counter() - self.t0
        todo = self.total - self.done
        rate = el / self.processed if self.processed else None
        eta = rate * todo if rate is not None else (0.0 if todo == 0 else None)
        width = 20
        fill = int(width * self.done / max(self.total, 1))
        bar = "#" * fill + "-" * (width - fill)
        s = rec.get("seconds") or {}
        what = ("reused" if rec.get("reused") else
                f"{rec['status']} {s.get('total', 0.0):.1f}s" if rec["status"] == "ok"
                else f"SUSPECT {s.get('total', 0.0):.1f}s" if rec["status"] == "suspect"
                else "FAILED")
        err = f": {rec['error'][:80]}" if not written(rec) else ""
        print(f"{self.prefix}[{bar}] {self.done:>{len(str(self.total))}}/{self.total} "
              f"{rec['id']} {what}{err} | {self.ok} ok, "
              + (f"{self.suspect} suspect, " if self.suspect else "")
              + f"{self.failed} failed | elapsed "
              f"{_fmt_s(el)}, ETA {_fmt_s(eta)}", file=self.stream, flush=True)
        if written(rec) and not rec.get("reused"):
            for w in rec.get("warnings") or []:
                print(f"{self.prefix}  {rec['id']}: warning: {w}", file=self.stream, flush=True)


# ---------------------------------------------------------------------------------------
# Scheduling
# ---------------------------------------------------------------------------------------
# Record statuses of a subject whose outputs were written: plausible, or flagged by
# torch_flatten.qc (its folder is complete, the reasons are in its metrics.json).
WRITTEN = ("ok", "suspect")


def written(rec) -> bool:
    """Does this summary record's subject have a complete output folder?"""
    return rec["status"] in WRITTEN


def _status_of(metrics):
    """``ok`` or ``suspect``, from a subject's metrics.json (results written before the
    quality check existed are ``ok``)."""
    return "suspect" if (metrics or {}).get("status") == "suspect" else "ok"


def _headline(metrics):
    td = metrics.get("template_distance_vox") or {}
    return {"template_distance_median_vox": td.get("median"),
            "template_distance_p95_vox": td.get("p95"),
            "distortion_above_min": metrics.get("distortion_above_min"),
            "flipped_tets": metrics.get("flipped_tets"),
            "iterations": metrics.get("iterations"), "converged": metrics.get("converged"),
            "n_tets": metrics.get("n_tets"), "h_mm": metrics.get("h_mm")}


def _record(subject, status, *, error=None, metrics=None, seconds=None, reused=False,
            rank=0, batch=None, out=None):
    rec = {"id": subject.id, "status": status, "error": error or "",
           "seg": subject.seg, "image": subject.image, "reused": bool(reused),
           "rank": rank, "batch": batch,
           "out_dir": os.path.join(out, subject.id) if (out and status in WRITTEN) else ""}
    rec.update(_headline(metrics or {}))
    rec["warnings"] = [str(w) for w in (metrics or {}).get("warnings") or []]
    rec["seconds"] = {k: float(v) for k, v in (seconds or {}).items()
                      if isinstance(v, (int, float))}
    return rec


class _Stop:
    """SIGINT: the first one asks for a clean stop after the subject being written, a
    second one interrupts at once."""

    def __init__(self):
        self.requested = False
        self._old = None

    def __enter__(self):
        import threading
        if threading.current_thread() is threading.main_thread():
            self._old = signal.signal(signal.SIGINT, self._handler)
        return self

    def _handler(self, signum, frame):
        if self.requested:
            raise KeyboardInterrupt
        self.requested = True
        print(f"{PROG}: interrupted: stopping after the subject being written (Ctrl-C "
              "again to stop at once)", file=sys.stderr, flush=True)

    def __exit__(self, *exc):
        if self._old is not None:
            signal.signal(signal.SIGINT, self._old)
        return False


@contextlib.contextmanager
def _single_thread_env():
    """Spawned pool workers inherit these: one BLAS / OpenMP thread each."""
    keys = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS")
    old = {k: os.environ.get(k) for k in keys}
    os.environ.update({k: "1" for k in keys})
    try:
        yield
    finally:
        for k, v in old.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


class _Preparer:
    """Runs :func:`prepare_task` in order, inline (``workers=0``) or in a spawned process
    pool that keeps at most ``window`` subjects ahead of the consumer.  A worker that
    dies (a crash in fTetWild) breaks the pool: a fresh pool is made and unfinished
    subjects are retried once; a subject that breaks the pool twice fails."""

    def __init__(self, tasks, workers, window):
        self.tasks = list(tasks)
        self.workers = int(workers)
        self.window = max(int(window), 1)
        self.next = 0
        self.futures = {}
        self.crashes = {}
        self.pool = None
        self._env = None

    def __enter__(self):
        if self.workers > 0 and self.tasks:
            self._env = _single_thread_env()
            self._env.__enter__()
            self._new_pool()
        return self

    def _new_pool(self):
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor
        self.pool = ProcessPoolExecutor(max_workers=min(self.workers, len(self.tasks)),
                                        mp_context=mp.get_context("spawn"),
                                        initializer=_worker_init)

    def _fill(self, upto):
        while self.pool is not None and self.next < len(self.tasks) and (
                self.next <= upto or len(self.futures) < self.window):
            i = self.next
            self.futures[i] = self.pool.submit(prepare_task, self.tasks[i])
            self.next += 1

    def get(self, i):
        """The result of task ``i`` (tasks are consumed in increasing order)."""
        if self.pool is None:
            return prepare_task(self.tasks[i])
        from concurrent.futures.process import BrokenProcessPool
        while True:
            self._fill(i)
            fut = self.futures[i]
            try:
                out = fut.result()
                del self.futures[i]
                self._fill(i)
                return out
            except BrokenProcessPool:
                pending = sorted(self.futures)
                ok = {j for j in pending if self._finished_ok(self.futures[j])}
                for j in pending:
                    if j not in ok:
                        self.crashes[j] = self.crashes.get(j, 0) + 1
                with contextlib.suppress(Exception):
                    self.pool.shutdown(wait=False, cancel_futures=True)
                keep = {j: f for j, f in self.futures.items() if j in ok}
                self.futures = keep
                self._new_pool()
                for j in pending:
                    if j in keep:
                        continue
                    if self.crashes.get(j, 0) >= 2:
                        from concurrent.futures import Future
                        f = Future()
                        f.set_result({"id": self.tasks[j][0], "ok": False, "seconds": 0.0,
                                      "error": "the worker process died while preparing this "
                                               "subject (crash in meshing?)"})
                        self.futures[j] = f
                    else:
                        self.futures[j] = self.pool.submit(prepare_task, self.tasks[j])

    @staticmethod
    def _finished_ok(f):
        return f.done() and not f.cancelled() and f.exception() is None

    def cancel(self):
        if self.pool is not None:
            for f in self.futures.values():
                f.cancel()
            self.pool.shutdown(wait=False, cancel_futures=True)
            self.pool = None

    def __exit__(self, *exc):
        if self.pool is not None:
            self.pool.shutdown(wait=True, cancel_futures=True)
            self.pool = None
        if self._env is not None:
            self._env.__exit__(None, None, None)
        return False


def run_cohort(subjects, out, options=None, *, device="cpu", workers=0, batch_size=4,
               resume=True, rank=0, world_size=1, quiet=False, progress=None):
    """Flatten this rank's share of ``subjects`` into ``out`` (one folder per subject).

    Parameters
    ----------
    subjects : all subjects of the cohort (:func:`discover`); this call handles
        ``shard(subjects, rank, world_size)``.
    out : output folder.
    options : :class:`CohortOptions`.
    device : solver / resampling device.
    workers : process-pool size for the CPU-bound stages (0: in this process).
    batch_size : subjects per :func:`flatten_batch` solve (fixed batches by position).
    resume : skip subjects whose outputs are complete and match (:func:`subject_status`).

    Returns
    -------
    dict with ``records`` (one per subject of the shard, sorted by id), ``wall_seconds``,
    ``processed`` (subjects run now, not reused), ``interrupted``.
    """
    from .flatten import flatten_batch
    from .pipeline import finish_subject

    options = options or CohortOptions()
    out = os.path.abspath(out)
    batch_size = max(int(batch_size), 1)
    mine = shard(subjects, rank, world_size)
    prog = progress or Progress(len(mine), rank=rank, world=world_size, quiet=quiet)
    t_start = time.perf_counter()
    records = {}
    solver_opts = dict(options.solver_options)

    # ---- hashes (threads: hashlib and zlib release the GIL) and resume state ---------
    from concurrent.futures import ThreadPoolExecutor

    def _hash(s):
        try:
            return s.id, subject_hashes(s), None
        except Exception as exc:
            return s.id, None, _describe(exc)

    with ThreadPoolExecutor(max(1, min(4, workers or 1))) as tp:
        hashed = {sid: (h, e) for sid, h, e in tp.map(_hash, mine)}
    state = {}
    for s in mine:
        h, err = hashed[s.id]
        if err is not None:
            records[s.id] = _record(s, "failed", error=err, rank=rank)
            state[s.id] = "failed"
            continue
        sdir = os.path.join(out, s.id)
        done, why, metrics = (subject_status(sdir, h, options, s.id in options.swap_sides)
                              if resume else (False, "", None))
        if done:
            records[s.id] = _record(s, _status_of(metrics), metrics=metrics,
                                    seconds=metrics.get("seconds"), reused=True, rank=rank,
                                    batch=(metrics.get("cohort") or {}).get("batch", {}).get("index"),
                                    out=out)
            state[s.id] = "done"
        else:
            state[s.id] = "todo"
    batches = [mine[i:i + batch_size] for i in range(0, len(mine), batch_size)]
    # Which subjects must be prepared: every valid member of a batch with work left (done
    # members too: the batch must be solved exactly as an uninterrupted run solves it).
    tasks, task_of = [], {}
    for b in batches:
        if not any(state[s.id] == "todo" for s in b):
            continue
        for s in b:
            if state[s.id] == "failed":
                continue
            h = hashed[s.id][0]
            cache = mesh_cache_path(out, h, options)
            fallback = os.path.join(out, s.id, "mesh.npz") if state[s.id] == "done" else None
            if state[s.id] == "done" and not os.path.isfile(cache) and not (
                    fallback and os.path.isfile(fallback)):
                continue                     # cannot reproduce its mesh: leave it out
            task_of[s.id] = len(tasks)
            tasks.append((s.id, s.seg, s.image, options, cache, fallback,
                          # fTetWild threads itself; pool workers get one thread each.
                          {"num_threads": 1} if workers > 0 and options.mesher == "ftetwild"
                          else {}))
    for s in mine:                           # reused / failed-early show up at once
        if state[s.id] != "todo" and s.id in records:
            prog.update(records[s.id])
    n_todo = sum(v == "todo" for v in state.values())
    prog.note(f"{len(mine)} subjects on this rank: {n_todo} to do, "
              f"{sum(v == 'done' for v in state.values())} already done, "
              f"{len(batches)} batch(es) of <= {batch_size}; {workers} worker process(es); "
              f"device {device}")
    interrupted = False
    window = max(workers, 1) + batch_size
    with _Stop() as stop, _Preparer(tasks, workers, window) as prep:
        for bi, b in enumerate(batches):
            if stop.requested:
                interrupted = True
                break
            members = [s for s in b if s.id in task_of]
            if not any(state[s.id] == "todo" for s in members):
                continue
            got = []
            for s in members:
                r = prep.get(task_of[s.id])
                for note in r.get("notes") or []:
                    print(f"{getattr(prog, 'prefix', '')}{PROG}: {s.id}: warning: {note}",
                          file=getattr(prog, "stream", sys.stderr), flush=True)
                if r["ok"]:
                    got.append((s, r["prepared"]))
                elif state[s.id] == "todo":
                    rec = _record(s, "failed", error=r["error"], rank=rank, batch=bi,
                                  seconds={"prepare": r["seconds"]})
                    records[s.id] = rec
                    state[s.id] = "failed"
                    prog.update(rec)
            if not got:
                continue
            results, solve_err, t_solve = _solve(got, options, solver_opts, device,
                                                 flatten_batch)
            tets_total = sum(len(p.tets) for _, p in got) or 1
            for (s, p), res in zip(got, results):
                if state[s.id] != "todo":
                    continue
                if stop.requested:
                    interrupted = True
                    break
                if isinstance(res, BaseException) or res is None:
                    err = solve_err.get(s.id, "solver failed")
                    rec = _record(s, "failed", error=err, rank=rank, batch=bi,
                                  seconds=p.seconds)
                else:
                    rec = _finish(s, p, res, out, options, device, hashed[s.id][0], bi,
                                  [m.id for m, _ in got], t_solve * len(p.tets) / tets_total,
                                  t_solve, rank, finish_subject)
                records[s.id] = rec
                state[s.id] = rec["status"]
                prog.update(rec)
            if interrupted:
                break
        if interrupted or stop.requested:
            prep.cancel()
    interrupted = False
    for s in mine:
        if s.id not in records:            # only after a stop request
            records[s.id] = _record(s, "failed", error=NOT_RUN, rank=rank)
            interrupted = True
        h = hashed[s.id][0]
        records[s.id]["input_sha256"] = h["input"] if h else None     # for reconcile()
    return {"records": [records[s.id] for s in mine],
            "wall_seconds": time.perf_counter() - t_start,
            "processed": sum(1 for r in records.values() if not r["reused"]
                             and r["error"] != NOT_RUN),
            "interrupted": interrupted}


def _solve(got, options, solver_opts, device, flatten_batch):
    """One flatten_batch over the prepared subjects; if it fails, each alone (so one bad
    mesh fails alone).  Returns (results list, errors by id, seconds)."""
    t0 = time.perf_counter()
    errors = {}
    inputs = [{**p.solver_input(), "swap_sides": s.id in options.swap_sides} for s, p in got]
    try:
        results = flatten_batch(inputs, lam=options.lam, device=device, **solver_opts)
    except Exception:
        if len(got) == 1:
            results = [None]
            errors[got[0][0].id] = _describe(sys.exc_info()[1])
        else:
            results = []
            for (s, _), inp in zip(got, inputs):
                try:
                    results.append(flatten_batch([inp], lam=options.lam, device=device,
                                                 **solver_opts)[0])
                except Exception as exc:
                    results.append(None)
                    errors[s.id] = _describe(exc)
    return results, errors, time.perf_counter() - t0


def _finish(s, p, res, out, options, device, hashes, bi, member_ids, share, t_batch, rank,
            finish_subject):
    sdir = os.path.join(out, s.id)
    extra = {"cohort": {"id": s.id, "input_sha256": hashes["input"],
                        "seg_sha256": hashes["seg"], "image_sha256": hashes["image"],
                        "options": options.result_key(),
                        "options_sha256": options.result_hash(),
                        "swap_sides": s.id in options.swap_sides,
                        "batch": {"index": bi, "members": member_ids,
                                  "solve_seconds": t_batch}}}
    try:
        if os.path.islink(sdir):
            raise ValueError(f"{sdir}: subject folder is a symbolic link; refusing to write")
        force = os.path.isdir(sdir)
        with warnings_caught():     # they are in metrics["warnings"]; Progress shows them
            out_ = finish_subject(p, res, sdir, device=device, voxel_size=options.voxel_size,
                                  force=force, preview=options.preview, solve_seconds=share,
                                  extra_metrics=extra,
                                  swap_hint=f"rerun the cohort with --swap-sides {s.id}")
        return _record(s, _status_of(out_["metrics"]), metrics=out_["metrics"],
                       seconds=out_["seconds"], rank=rank,
                       batch=bi, out=out)
    except Exception as exc:
        return _record(s, "failed", error=_describe(exc), rank=rank, batch=bi,
                       seconds=p.seconds)


# ---------------------------------------------------------------------------------------
# Summary and report
# ---------------------------------------------------------------------------------------
# A spreadsheet reads a cell starting with one of these as a formula (CSV injection).
_FORMULA_START = ("=", "+", "-", "@", "\t", "\r")


def csv_escape(text) -> str:
    """``text`` made safe as a spreadsheet cell: a leading ``= + - @``, tab or carriage
    return gets a ``'`` in front (the usual defence, shown by spreadsheets as text).
    :func:`csv_unescape` undoes it."""
    text = str(text)
    return "'" + text if text.startswith(_FORMULA_START) else text


def csv_unescape(text) -> str:
    """Undo :func:`csv_escape` (for readers of summary.csv)."""
    text = "" if text is None else str(text)
    return text[1:] if text.startswith("'") and text[1:].startswith(_FORMULA_START) else text


def _csv_value(v):
    if v is None:
        return ""
    if isinstance(v, bool):
        return "1" if v else "0"
    if isinstance(v, float):
        return f"{v:.6g}" if math.isfinite(v) else ""
    if isinstance(v, int):
        return str(v)           # a number we wrote, negative or not, stays a number
    # A bare CR would end the row for readers (lines end in LF, so the csv module does
    # not quote it); as LF the cell is quoted and the file keeps one row per subject.
    return csv_escape(v).replace("\r\n", "\n").replace("\r", "\n")


def _row(rec):
    s = rec.get("seconds") or {}
    row = {k: rec.get(k) for k in SUMMARY_COLUMNS}
    row["warnings"] = "; ".join(rec["warnings"])
    for st in STAGE_COLUMNS + ("total",):
        row[f"seconds_{st}"] = s.get(st)
    return row


def cohort_stats(records, wall_seconds, processed):
    """Counts, throughput and the share of time per stage.

    ``processed`` is how many subjects this run attempted (failed ones included);
    ``flattened`` counts those it flattened successfully, and only they make
    ``subjects_per_minute`` (failed and reused subjects would inflate it)."""
    done = [r for r in records if written(r)]
    fresh = [r for r in done if not r["reused"]]
    stage = {st: sum((r["seconds"] or {}).get(st, 0.0) for r in fresh) for st in STAGE_COLUMNS}
    tot = sum(stage.values()) or 1.0
    return {"n_subjects": len(records), "ok": sum(r["status"] == "ok" for r in records),
            "suspect": sum(r["status"] == "suspect" for r in records),
            "failed": sum(not written(r) for r in records),
            "reused": sum(bool(r["reused"]) for r in records),
            "processed": processed, "flattened": len(fresh), "wall_seconds": wall_seconds,
            "subjects_per_minute": (60.0 * len(fresh) / wall_seconds)
            if wall_seconds > 0 and fresh else None,
            "stage_seconds": stage,
            "stage_share": {k: v / tot for k, v in stage.items()}}


def write_summary(out, records, meta):
    """Write ``summary.csv`` (columns :data:`SUMMARY_COLUMNS`, one row per subject sorted
    by id) and ``summary.json`` (``cohort``: run statistics and options; ``subjects``: per
    id status, error, headline metrics, seconds per stage) atomically.

    Text cells of the CSV that a spreadsheet would run as a formula are escaped
    (:func:`csv_escape`; ids such as ``-2-3`` too); summary.json keeps the raw values."""
    from .outputs import atomic_path, write_json

    records = sorted(records, key=lambda r: r["id"])
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=list(SUMMARY_COLUMNS), lineterminator="\n")
    w.writeheader()
    for r in records:
        w.writerow({k: _csv_value(v) for k, v in _row(r).items()})
    with atomic_path(os.path.join(out, "summary.csv")) as tmp:
        with open(tmp, "w", newline="") as fh:
            fh.write(buf.getvalue())
    subjects = {}
    for r in records:
        subjects[r["id"]] = {k: r[k] for k in ("status", "error", "warnings", "seg", "image",
                                               "reused", "rank", "batch", "out_dir")}
        subjects[r["id"]]["metrics"] = {k: r.get(k) for k in _headline({})}
        subjects[r["id"]]["seconds"] = r.get("seconds") or {}
    write_json(os.path.join(out, "summary.json"), {"cohort": meta, "subjects": subjects})


def _stats_line(meta):
    """``"3 ok, 1 failed, 2 reused (*) of 4; 1 flattened in 30.0 s = 2.00 subjects/minute
    (failed and reused subjects not counted)"``."""
    spm = meta.get("subjects_per_minute")
    flat = meta.get("flattened", meta.get("processed"))
    return (f"{meta['ok']} ok, "
            + (f"{meta['suspect']} suspect, " if meta.get("suspect") else "")
            + f"{meta['failed']} failed, {meta['reused']} reused (*) of "
            f"{meta['n_subjects']}; {flat} flattened in {meta['wall_seconds']:.1f} s"
            + (f" = {spm:.2f} subjects/minute" if spm else "")
            + (" (failed and reused subjects not counted)"
               if spm and (meta["failed"] or meta["reused"]) else ""))


def _md_num(v, fmt):
    return "" if v is None else format(v, fmt)


def _one_line(text) -> str:
    """``text`` with every run of whitespace (line breaks included) as one space."""
    return " ".join(str(text).split())


def _shorten(text, width) -> str:
    """``text`` on one line, cut to at most ``width`` characters at a word boundary with
    ``...`` (mid-word only when a single word is longer than half the width)."""
    text = _one_line(text)
    if len(text) <= width:
        return text
    room = max(width - 3, 1)
    cut = text.rfind(" ", 0, room + 1)
    head = text[:cut] if cut >= room // 2 else text[:room]
    return head.rstrip(" ,;:") + "..."


def _md_cell(text) -> str:
    """``text`` as one Markdown table cell: ``|`` escaped, line breaks as ``<br>``."""
    text = str(text).replace("\r\n", "\n").replace("\r", "\n")
    return "<br>".join(line.replace("|", "\\|") for line in text.split("\n"))


def write_report(out, records, meta):
    """``report.md`` (Markdown table + run statistics) and ``report.png`` (template
    distance, distortion, iterations and seconds per stage: per subject up to
    :data:`REPORT_BARS_MAX` subjects, as distributions beyond).

    The table has every subject's warnings in full and its error cut to
    :data:`REPORT_ERROR_CHARS` characters (both escaped for Markdown).  Distortion above
    the minimum is a fraction (0.012 = 1.2 %), as in summary.csv; the paper evaluation
    (``scripts/evaluate.py``) gives it in percent."""
    from .outputs import atomic_path

    records = sorted(records, key=lambda r: r["id"])
    st = meta
    lines = [f"# Cohort report: {meta.get('input') or 'demo'}", "",
             _stats_line(st)
             + f"; {meta.get('world_size', 1)} rank(s), {meta.get('workers')} worker "
               f"process(es) per rank, batch size {meta.get('batch_size')}, device "
               f"{meta.get('device')}.", ""]
    if st.get("flattened"):
        share = ", ".join(f"{k} {100 * v:.0f}%" for k, v in st["stage_share"].items()
                          if v >= 0.005)
        lines += [f"Time per stage (summed over processed subjects): {share}.", ""]
    lines += ["Distortion above min is a fraction (0.012 = 1.2 %), as in summary.csv's "
              "`distortion_above_min`.", "",
              "| id | status | template distance median (vox) | p95 (vox) | distortion above "
              "min (fraction) | flipped | iterations | tets | seconds | error | warnings |",
              "|---|---|---:|---:|---:|---:|---:|---:|---:|---|---|"]
    for r in records:
        err = _md_cell(_shorten(r["error"] or "", REPORT_ERROR_CHARS))
        warn = _md_cell("; ".join(str(w) for w in r.get("warnings") or []))
        lines.append(
            f"| {r['id']} | {r['status']}{' (reused)' if r['reused'] else ''} | "
            f"{_md_num(r['template_distance_median_vox'], '.3f')} | "
            f"{_md_num(r['template_distance_p95_vox'], '.3f')} | "
            f"{_md_num(r['distortion_above_min'], '.4f')} | "
            f"{'' if r['flipped_tets'] is None else r['flipped_tets']} | "
            f"{'' if r['iterations'] is None else r['iterations']} | "
            f"{'' if r['n_tets'] is None else r['n_tets']} | "
            f"{_md_num((r['seconds'] or {}).get('total'), '.1f')} | {err} | {warn} |")
    with atomic_path(os.path.join(out, "report.md")) as tmp:
        with open(tmp, "w") as fh:
            fh.write("\n".join(lines) + "\n")
    _report_png(os.path.join(out, "report.png"), records, meta)


# Up to this many subjects report.png draws one bar per subject; beyond, aggregates.
REPORT_BARS_MAX = 40
# Errors can hold a whole exception text; report.md keeps this much (summary.csv all).
REPORT_ERROR_CHARS = 120
_REPORT_PANELS = (("template_distance_median_vox", "template distance, median (voxels)"),
                  ("distortion_above_min", "distortion above minimum (fraction)"),
                  ("iterations", "solver iterations"))


def _report_png(path, records, meta):
    """report.png: per-subject bars for a small cohort, histograms, box plots and status
    counts beyond :data:`REPORT_BARS_MAX` subjects, so the figure size and the time to
    draw it stay bounded at any cohort size."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from .outputs import atomic_path

    if len(records) <= REPORT_BARS_MAX:
        fig = _report_bars(plt, records)
    else:
        fig = _report_aggregate(plt, records)
    spm = meta.get("subjects_per_minute")
    fig.suptitle(f"{meta['ok']} ok, {meta['failed']} failed (red) of {meta['n_subjects']}"
                 + (f"; {spm:.2f} subjects/min" if spm else ""), fontsize=10)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=80, format="png")
    plt.close(fig)


def _values(records, key):
    import numpy as np
    return np.array([np.nan if r.get(key) is None else float(r[key]) for r in records])


def _report_bars(plt, records):
    import numpy as np

    ids = [r["id"] for r in records]
    x = np.arange(len(ids))
    ok = np.array([written(r) for r in records], bool)
    fig, axes = plt.subplots(2, 2, figsize=(max(8, 0.45 * len(ids) + 4), 7.5))
    for ax, (key, title) in zip(axes.flat[:3], _REPORT_PANELS):
        v = _values(records, key)
        ax.bar(x[ok], np.nan_to_num(v[ok]), color="tab:blue")
        if key == "template_distance_median_vox":
            p95 = _values(records, "template_distance_p95_vox")
            ax.plot(x[ok], p95[ok], "k_", markersize=12, label="p95")
            ax.legend(loc="upper right", fontsize=7)
        for xi in x[~ok]:
            ax.axvline(xi, color="tab:red", alpha=0.3, lw=6)
        ax.set_title(title, fontsize=9)
    ax = axes.flat[3]
    bottom = np.zeros(len(ids))
    for st, col in zip(STAGE_COLUMNS, plt.cm.tab10.colors):
        v = np.array([(r["seconds"] or {}).get(st, 0.0) if written(r) else 0.0
                      for r in records])
        ax.bar(x, v, bottom=bottom, color=col, label=st)
        bottom += v
    ax.set_title("seconds per stage (reused: from the earlier run)", fontsize=9)
    ax.legend(fontsize=6, ncol=4, loc="upper right")
    for a in axes.flat:
        a.set_xticks(x)
        a.set_xticklabels(ids, rotation=60, ha="right", fontsize=6)
    return fig


def _report_aggregate(plt, records):
    import numpy as np

    ok = [r for r in records if written(r)]
    fig, axes = plt.subplots(2, 3, figsize=(15, 8))
    for ax, (key, title) in zip(axes.flat[:3], _REPORT_PANELS):
        v = _values(ok, key)
        v = v[np.isfinite(v)]
        if v.size:
            ax.hist(v, bins=min(50, max(5, int(np.sqrt(v.size)))), color="tab:blue")
            ax.axvline(np.median(v), color="k", lw=1, label=f"median {np.median(v):.3g}")
            ax.legend(loc="upper right", fontsize=7)
        ax.set_title(f"{title}: {v.size} subjects with outputs", fontsize=9)
        ax.set_ylabel("subjects")
    ax = axes.flat[3]
    p95 = _values(ok, "template_distance_p95_vox")
    p95 = p95[np.isfinite(p95)]
    if p95.size:
        ax.hist(p95, bins=min(50, max(5, int(np.sqrt(p95.size)))), color="tab:gray")
    ax.set_title("template distance, p95 (voxels)", fontsize=9)
    ax.set_ylabel("subjects")
    ax = axes.flat[4]
    fresh = [r for r in ok if not r["reused"]]
    data = [[(r["seconds"] or {}).get(st, 0.0) for r in fresh] for st in STAGE_COLUMNS]
    if fresh:
        ax.boxplot(data, showfliers=False)
        ax.set_xticks(range(1, len(STAGE_COLUMNS) + 1))
        ax.set_xticklabels(STAGE_COLUMNS, rotation=45, ha="right", fontsize=7)
    ax.set_title(f"seconds per stage, {len(fresh)} subjects flattened now", fontsize=9)
    ax = axes.flat[5]
    counts = {"ok": sum(r["status"] == "ok" and not r["reused"] for r in ok),
              "ok (reused)": sum(r["status"] == "ok" and bool(r["reused"]) for r in ok),
              "suspect": sum(r["status"] == "suspect" for r in ok),
              "failed": sum(not written(r) for r in records)}
    bars = ax.bar(list(counts), list(counts.values()),
                  color=["tab:blue", "tab:cyan", "tab:orange", "tab:red"])
    for b_, n in zip(bars, counts.values()):
        ax.annotate(str(n), (b_.get_x() + b_.get_width() / 2, b_.get_height()),
                    ha="center", va="bottom", fontsize=8)
    ax.set_title("subjects by status (failed ones: summary.csv, report.md)", fontsize=9)
    return fig


def _first_warning(rec, width=None):
    """``"warning: <first> (+N more)"`` (empty without warnings); with ``width``, the
    first warning is cut at a word boundary so that the whole fits in ``width``
    characters and the ``(+N more)`` count stays."""
    w = rec.get("warnings") or []
    if not w:
        return ""
    head, more = "warning: ", (f" (+{len(w) - 1} more)" if len(w) > 1 else "")
    first = _one_line(w[0])
    if width is not None:
        first = _shorten(first, max(width - len(head) - len(more), 8))
    return head + first + more


# Width of the error / warning column of the final table.
TABLE_NOTE_CHARS = 60


def format_table(records, meta, max_rows=30):
    """The final one-screen table (stdout).  ``distort frac`` is distortion above the
    minimum as a fraction (summary.csv's ``distortion_above_min``); errors and warnings
    are cut at a word boundary (``...``) to :data:`TABLE_NOTE_CHARS` characters, in full
    in summary.csv and report.md."""
    records = sorted(records, key=lambda r: r["id"])
    w = max([len(r["id"]) for r in records] + [2])
    head = (f"{'id':<{w}}  {'status':<7} {'dist med':>8} {'distort frac':>12} {'iters':>5} "
            f"{'tets':>6} {'sec':>6}  error / warning")
    lines = [head, "-" * len(head)]
    shown = records
    failed_first = sorted(records, key=lambda r: ("failed", "suspect", "ok").index(
        r["status"] if r["status"] in WRITTEN else "failed"))
    if len(records) > max_rows:
        shown = sorted(failed_first[:max_rows], key=lambda r: r["id"])
    for r in shown:
        f = lambda v, fmt: "" if v is None else format(v, fmt)  # noqa: E731
        note = (_shorten(r["error"], TABLE_NOTE_CHARS) if r["error"]
                else _first_warning(r, TABLE_NOTE_CHARS))
        lines.append(f"{r['id']:<{w}}  {r['status'] + ('*' if r['reused'] else ''):<7} "
                     f"{f(r['template_distance_median_vox'], '8.3f'):>8} "
                     f"{f(r['distortion_above_min'], '12.4f'):>12} "
                     f"{f(r['iterations'], 'd'):>5} {f(r['n_tets'], 'd'):>6} "
                     f"{f((r['seconds'] or {}).get('total'), '6.1f'):>6}  {note}")
    if len(records) > max_rows:
        lines.append(f"... {len(records) - max_rows} more rows in summary.csv")
    lines.append(_stats_line(meta))
    if meta.get("flattened"):
        lines.append("time per stage: " + ", ".join(
            f"{k} {100 * v:.0f}%" for k, v in meta["stage_share"].items() if v >= 0.005))
    return "\n".join(lines)


# ---------------------------------------------------------------------------------------
# Distributed helpers
# ---------------------------------------------------------------------------------------
def _dist_env():
    world = int(os.environ.get("WORLD_SIZE", "1") or 1)
    rank = int(os.environ.get("RANK", "0") or 0)
    local = int(os.environ.get("LOCAL_RANK", "0") or 0)
    local_world = int(os.environ.get("LOCAL_WORLD_SIZE", "1") or 1)
    return world, rank, local, local_world


class _Dist:
    """torch.distributed with gloo when WORLD_SIZE > 1 (only barriers are needed, and
    gloo's CPU barrier works the same on GPU nodes without tying up NCCL), else no-op."""

    def __init__(self, timeout_s):
        self.world, self.rank, self.local_rank, self.local_world = _dist_env()
        self.timeout_s = timeout_s
        self.on = False

    def __enter__(self):
        if self.world > 1:
            import datetime

            import torch.distributed as dist
            if not dist.is_initialized():
                dist.init_process_group("gloo", timeout=datetime.timedelta(seconds=self.timeout_s))
            self.on = True
        return self

    def barrier(self):
        if self.on:
            import torch.distributed as dist
            dist.barrier()

    def __exit__(self, *exc):
        if self.on:
            import torch.distributed as dist
            with contextlib.suppress(Exception):
                dist.destroy_process_group()
        return False


def _rank_file(out, rank, world):
    return os.path.join(out, STATE_DIR, f"rank{rank:04d}-of-{world:04d}.json")


LOCK_FILE = ".lock"


def _holder_text(fh):
    with contextlib.suppress(OSError, ValueError):
        os.lseek(fh, 0, os.SEEK_SET)
        info = json.loads(os.read(fh, 4096).decode("utf-8", "replace") or "{}")
        if isinstance(info, dict) and info:
            return (f"pid {info.get('pid')} on host {info.get('host')}, "
                    f"{info.get('world_size', 1)} rank(s), started {info.get('started')}")
    return "holder unknown"


@contextlib.contextmanager
def _out_lock(out, dist=None):
    """Hold ``<out>/.lock`` for the whole run: one lock per output folder, whatever the
    world size, so a plain run and a torchrun job (or two jobs) never share ``out``.

    Rank 0 takes an exclusive ``flock`` (it dies with the process, so a killed run
    leaves nothing held) and writes a holder record with a random job token.  Every rank
    then learns through one broadcast whether rank 0 got it (no rank waits on a rank
    that gave up) and the other ranks check that the lock file names their job's token.
    Raises :class:`InputError` naming the folder and the holder.
    """
    import fcntl
    import socket

    world = dist.world if dist is not None else 1
    rank = dist.rank if dist is not None else 0
    path = os.path.join(out, LOCK_FILE)
    fh = None
    problem, token = None, None
    try:
        if rank == 0:
            fh = os.open(path, os.O_RDWR | os.O_CREAT, 0o666)   # no truncation: the holder
            try:                                                # record stays readable
                fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError:
                problem = (f"another cohort run is using this output folder "
                           f"({_holder_text(fh)}); wait for it to end or choose another "
                           "--out")
            else:
                token = os.urandom(8).hex()
                rec = json.dumps({"pid": os.getpid(), "host": socket.gethostname(),
                                  "world_size": world, "token": token,
                                  "started": time.strftime("%Y-%m-%d %H:%M:%S")})
                os.ftruncate(fh, 0)
                os.pwrite(fh, rec.encode(), 0)
        if world > 1 and dist is not None and dist.on:
            import torch.distributed as tdist
            box = [problem, token]
            tdist.broadcast_object_list(box, src=0)
            problem, token = box
            if rank != 0 and problem is None:
                problem = _check_job_lock(path, token)
            # Every rank must agree before any of them starts work.
            seen = [None] * world
            tdist.all_gather_object(seen, problem)
            problem = problem or next((p for p in seen if p), None)
        if problem is not None:
            raise InputError(out, problem)
        yield
    finally:
        if fh is not None:
            os.close(fh)         # releases the flock


def _check_job_lock(path, token):
    """A non-zero rank: is ``path`` the lock rank 0 of this job holds?"""
    try:
        with open(path) as f:
            info = json.load(f)
    except (OSError, ValueError) as exc:
        return f"cannot read the lock file {path} ({exc}); is --out on a shared file system?"
    if not isinstance(info, dict) or info.get("token") != token:
        return (f"the lock file {path} is not held by this job's rank 0; is --out the same "
                "shared folder on every node?")
    return None


# Staged folders of outputs.staged_output_dir: ".<id>.partial-XXXXXXXX" (tempfile.mkdtemp
# adds 8 characters) and ".<id>.old-XXXXXXXX" (the previous result during the swap).
_STAGE_RE = re.compile(r"^\.(?P<id>[A-Za-z0-9._-]+)\.(?P<kind>partial|old)-[a-z0-9_]{8}$")


def _owned_by_live_process_here(folder):
    """True when ``folder`` carries the owner file of ``outputs.staged_output_dir`` and it
    names a live process of this host (a writer outside the cohort lock, such as a
    ``torch-flatten`` run into ``<out>/<id>``)."""
    import socket

    from . import outputs
    owner = getattr(outputs, "OWNER_FILE", None)
    gone = getattr(outputs, "_owner_gone", None)
    if owner is None or gone is None:
        return False
    try:
        with open(os.path.join(folder, owner)) as fh:
            host = json.load(fh).get("host")
    except (OSError, ValueError, AttributeError):
        return False
    return host == socket.gethostname() and not gone(folder)


def clean_stale_staging(out):
    """Remove staging folders that killed runs left in ``out``; call with ``out``'s lock
    held: then no cohort run can be writing, so only a folder whose owner file names a
    live process of this host is kept.  Only folders directly in ``out`` and named by
    :data:`_STAGE_RE` are touched (never links, files, or anything deeper).  An ``.old-``
    folder whose subject folder is missing (killed between the two renames of the swap)
    holds the previous complete result: it is put back instead.  Returns the names
    removed or put back."""
    import shutil

    from . import outputs
    owner = getattr(outputs, "OWNER_FILE", None)
    done = []
    try:
        names = sorted(os.listdir(out))
    except OSError:
        return done
    for name in names:
        m = _STAGE_RE.match(name)
        path = os.path.join(out, name)
        if m is None or os.path.islink(path) or not os.path.isdir(path) \
                or _owned_by_live_process_here(path):
            continue
        dest = os.path.join(out, m["id"])
        if m["kind"] == "old" and not os.path.lexists(dest):
            try:
                if owner:
                    with contextlib.suppress(FileNotFoundError):
                        os.unlink(os.path.join(path, owner))
                os.replace(path, dest)
                done.append(name)
                continue
            except OSError:
                pass
        shutil.rmtree(path, ignore_errors=True)
        if not os.path.lexists(path):
            done.append(name)
    return done


# ---------------------------------------------------------------------------------------
# Command line
# ---------------------------------------------------------------------------------------
def _default_workers(local_world=1):
    """min(4, CPUs per rank), on CPU too: meshing is ~80 % of the work and each worker
    meshes on one thread, so a pool one core smaller than the machine leaves meshing
    half-serial.  On 2 cores, 8 demo subjects: 2 workers 13.1-13.7 subjects/min, 1 worker
    7.6-8.6, in-process 9.7 (the solve in the main process overlaps the pool fine)."""
    n = max(1, (os.cpu_count() or 1) // max(local_world, 1))
    return max(1, min(4, n))


def _number(kind, low=None, low_open=False, what=""):
    """An argparse ``type`` that accepts a finite ``kind`` (int / float) at or above
    ``low`` (above it with ``low_open``); argparse names the option in its error."""
    def parse(text):
        try:
            v = kind(text)
        except (TypeError, ValueError):
            raise argparse.ArgumentTypeError(f"{text!r} is not {what or kind.__name__}") \
                from None
        if not math.isfinite(v) or (low is not None and (v <= low if low_open else v < low)):
            raise argparse.ArgumentTypeError(
                f"{text!r}: must be {what or 'a finite number'}")
        return v
    return parse


def build_parser(prog="flatten_cohort.py"):
    from .optim import DIRECTIONS

    pos_float = _number(float, 0.0, True, "a finite number > 0")

    p = argparse.ArgumentParser(
        prog=prog,
        description="Flatten a cohort of placenta segmentations (folder or CSV manifest); "
                    "without INPUT, a small demo cohort of phantoms is generated and "
                    "flattened. Writes one folder per subject (the layout of docs/outputs.md) "
                    "plus summary.csv, "
                    "summary.json, report.md and report.png. Exit status: 0 all ok, 1 some "
                    "failed, 3 none failed but some are flagged suspect, 2 bad usage or "
                    "input listing, 130 interrupted.",
        epilog="Folder naming rule: <id>_seg.nii.gz (+ optional <id>_image.nii.gz; .nii "
               "also), or one sub-folder <id>/ holding seg.nii.gz (+ image.nii.gz). Manifest: "
               "CSV with columns id,seg,image (paths relative to the CSV). Ids: "
               "[A-Za-z0-9._-], unique. Under torchrun subjects are sharded by rank.")
    p.add_argument("input", metavar="INPUT", nargs="?", default=None,
                   help="folder or CSV manifest (default: generate the demo cohort)")
    p.add_argument("--out", metavar="DIR", default="cohort_out",
                   help="output folder (default ./cohort_out)")
    p.add_argument("--device", default="cpu",
                   help="cpu or cuda[:n] (default cpu); 'cuda' under torchrun means "
                        "cuda:LOCAL_RANK")
    p.add_argument("--workers", type=_number(int, 0, what="an integer >= 0"), default=None,
                   metavar="N",
                   help="processes for the CPU-bound stages (load, mask, meshing); 0 = "
                        "in the main process (default min(4, CPUs per rank))")
    p.add_argument("--batch-size", type=_number(int, 1, what="an integer >= 1"), default=None,
                   metavar="B",
                   help="subjects per batched solve (default 1 on cpu, where batching does "
                        "not speed the solve up and a batch delays its first subject, 8 on "
                        "cuda)")
    p.add_argument("--resume", dest="resume", action="store_true", default=True,
                   help="skip subjects whose outputs are complete and match (default)")
    p.add_argument("--no-resume", dest="resume", action="store_false",
                   help="redo every subject (the mesh cache is still used)")
    p.add_argument("--lam", type=pos_float, default=1.0,
                   help="distortion weight, > 0 (default 1)")
    p.add_argument("--tets", type=_number(int, 100, what="an integer >= 100"), default=6500,
                   metavar="N",
                   help="target tets per subject (default 6500)")
    p.add_argument("--label", type=int, default=None, metavar="N",
                   help="placenta label value (default: any non-zero voxel)")
    p.add_argument("--threshold", type=pos_float, default=None, metavar="T",
                   help="binarise a probability-map segmentation at T > 0 (voxels >= T; "
                        "default: the segmentation is a label map; not with --label); part "
                        "of the options resume checks")
    p.add_argument("--template-voxel", "--voxel-size", dest="voxel_size", type=pos_float,
                   default=None, metavar="MM",
                   help="template voxel size (default: smallest input voxel size)")
    p.add_argument("--h", type=pos_float, default=None, metavar="MM",
                   help="template half height for every subject (default: per subject)")
    p.add_argument("--max-iter", type=_number(int, 1, what="an integer >= 1"), default=None,
                   metavar="N",
                   help="solver iteration cap (default: the solver's)")
    p.add_argument("--tol", type=pos_float, default=None,
                   help="solver gradient tolerance, > 0 (default: the solver's)")
    p.add_argument("--mesher", default="lattice", choices=("lattice", "ftetwild"),
                   help="tet mesher: lattice (default; deterministic, seconds) or ftetwild "
                        "(not reproducible, minutes on fine grids)")
    p.add_argument("--method", default=None, choices=sorted(DIRECTIONS),
                   help="solver direction (default newton; gd is the paper's plain descent)")
    p.add_argument("--no-preview", action="store_true", help="no preview.png per subject")
    p.add_argument("--swap-sides", metavar="IDS", action="append", default=[],
                   help="comma-separated subject ids whose fetal/maternal labels are "
                        "exchanged (for a side vote flagged ambiguous; repeatable)")
    p.add_argument("--demo-dir", metavar="DIR", default=None,
                   help="where the demo cohort is generated (default: a temporary folder)")
    p.add_argument("--demo-size", default="demo", help=argparse.SUPPRESS)
    p.add_argument("--demo-n", type=int, default=None, help=argparse.SUPPRESS)
    p.add_argument("--dist-timeout", type=pos_float, default=24 * 3600.0, metavar="S",
                   help="seconds a rank waits for the others at the final barrier")
    p.add_argument("--quiet", action="store_true", help="no progress lines")
    return p


def _err(msg):
    print(f"{PROG}: error: {msg}", file=sys.stderr, flush=True)


def _options(args):
    solver = {}
    if args.max_iter is not None:
        solver["max_iter"] = int(args.max_iter)
    if args.tol is not None:
        solver["tol"] = float(args.tol)
    if args.method is not None:
        solver["method"] = args.method
    swaps = frozenset(i.strip() for a in args.swap_sides for i in a.split(",") if i.strip())
    return CohortOptions(lam=args.lam, target_tets=args.tets, label=args.label,
                         voxel_size=args.voxel_size, h=args.h, solver_options=solver,
                         preview=not args.no_preview, swap_sides=swaps,
                         threshold=args.threshold, mesher=args.mesher)


def _resolve_device(device, local_rank, world):
    import torch
    dev = str(device)
    if dev == "cuda" and world > 1:
        dev = f"cuda:{local_rank}"
    d = torch.device(dev)
    if d.type == "cuda":
        if not torch.cuda.is_available():
            raise ListingError(f"--device {device}: CUDA is not available here")
        if d.index is not None and d.index >= torch.cuda.device_count():
            raise ListingError(f"--device {dev}: only {torch.cuda.device_count()} GPU(s)")
        if d.index is not None:
            torch.cuda.set_device(d)
    elif d.type != "cpu":
        raise ListingError(f"--device {device}: use cpu or cuda[:n]")
    return dev


def make_demo(demo_dir, size="demo", n=None):
    """Generate the bundled demo cohort (phantoms, their images with amniotic fluid and
    the uterine wall around the organ) into ``demo_dir``; return the folder."""
    from .phantoms import make_cohort
    os.makedirs(demo_dir, exist_ok=True)
    make_cohort(demo_dir, n=n, size=size, surroundings=True)
    return demo_dir


def main(argv=None, prog="flatten_cohort.py") -> int:
    """Entry point of ``scripts/flatten_cohort.py`` and ``torch-flatten cohort``; returns
    the exit status."""
    parser = build_parser(prog)
    try:
        args = parser.parse_args(argv)
        if args.label is not None and args.threshold is not None:
            parser.error("give either --label (one label of an integer labelmap) or "
                         "--threshold (a probability map), not both")
    except SystemExit as exc:          # argparse: 2 on bad usage, 0 on --help
        return int(exc.code or 0)
    world, rank, local_rank, local_world = _dist_env()
    workers = (args.workers if args.workers is not None
               else _default_workers(local_world))
    if args.batch_size is None:
        args.batch_size = 8 if str(args.device).startswith("cuda") else 1
    out = os.path.abspath(args.out)
    if os.path.exists(out) and not os.path.isdir(out):
        _err(f"{out}: output path exists and is not a folder")
        return EXIT_USAGE
    try:
        with _Dist(args.dist_timeout) as dist:
            return _main(args, dist, workers, out)
    except (ListingError, InputError) as exc:
        _err(str(exc))
        return EXIT_USAGE
    except KeyboardInterrupt:
        _err("interrupted")
        return EXIT_INTERRUPTED


def _main(args, dist, workers, out):
    os.makedirs(out, exist_ok=True)
    device = _resolve_device(args.device, dist.local_rank, dist.world)
    with _out_lock(out, dist):
        return _run_locked(args, dist, workers, out, device)


def _run_locked(args, dist, workers, out, device):
    import torch
    world, rank = dist.world, dist.rank
    t0 = time.perf_counter()
    if rank == 0:
        removed = clean_stale_staging(out)
        if removed and not args.quiet:
            print(f"{PROG}: cleaned up {len(removed)} staging folder(s) left in {out} by a "
                  f"run that was killed: {', '.join(removed[:5])}"
                  + (" ..." if len(removed) > 5 else ""), file=sys.stderr, flush=True)
    # ---- inputs -----------------------------------------------------------------------
    input_desc = args.input
    if args.input is None:
        demo_dir = args.demo_dir
        if demo_dir is None:
            # Inside the output folder: the results' metrics name these inputs, so they
            # must outlive the run, and nothing is left in the temp folder.
            demo_dir = os.path.join(out, ".demo_input")
        demo_dir = os.path.abspath(demo_dir)
        if rank == 0:
            if not args.quiet:
                print(f"{PROG}: no INPUT given: generating the demo cohort (phantoms) in "
                      f"{demo_dir}", file=sys.stderr, flush=True)
            make_demo(demo_dir, args.demo_size, args.demo_n)
        dist.barrier()
        input_desc = f"demo cohort in {demo_dir}"
        subjects = discover_folder(demo_dir)
    else:
        subjects = discover(args.input)
    check_layout(subjects, out)
    options = _options(args)
    unknown = sorted(options.swap_sides - {s.id for s in subjects})
    if unknown:
        raise ListingError(f"--swap-sides names subjects that are not in {input_desc}: "
                           f"{', '.join(unknown)}")
    if world > 1:      # ranks of a node share its cores
        torch.set_num_threads(max(1, (os.cpu_count() or 1) // max(dist.local_world, 1)))
    rank_file = _rank_file(out, rank, world)
    os.makedirs(os.path.dirname(rank_file), exist_ok=True)
    with contextlib.suppress(FileNotFoundError):
        os.unlink(rank_file)
    dist.barrier()                   # no rank reads a stale file of another
    res = run_cohort(subjects, out, options, device=device, workers=workers,
                     batch_size=args.batch_size, resume=args.resume, rank=rank,
                     world_size=world, quiet=args.quiet)
    from .outputs import write_json
    write_json(rank_file, {"records": res["records"], "wall_seconds": res["wall_seconds"],
                           "processed": res["processed"],
                           "interrupted": res["interrupted"]})
    dist.barrier()
    if rank != 0:
        # Wait until rank 0 has written the summary: torchrun stops the other ranks as
        # soon as one exits non-zero.  Rank 0's exit status is the cohort's.
        dist.barrier()
        return EXIT_OK
    try:
        return _merge(args, out, world, subjects, input_desc, options, workers, t0)
    finally:
        dist.barrier()


def reconcile(records, out, options):
    """The records as the subject folders now are: every ``ok`` record is checked against
    ``<out>/<id>`` (:func:`subject_status` with the record's input hash) and its headline
    metrics, warnings, seconds and batch are read back from the folder's metrics.json, so
    the summary says what is on disk even if something rewrote a folder during the run.
    A folder that no longer holds this run's result turns its record ``failed``, with
    the reason.  Failed records are kept as they are."""
    fixed = []
    for r in records:
        if not written(r):
            fixed.append(r)
            continue
        sdir = os.path.join(out, r["id"])
        done, why, metrics = subject_status(sdir, {"input": r.get("input_sha256")}, options,
                                            r["id"] in options.swap_sides)
        r = dict(r)
        if not done:
            r.update(_headline({}))
            r.update(status="failed", out_dir="", warnings=[], reused=False,
                     error=f"{sdir}: the folder no longer holds this run's result "
                           f"({why}); was another run writing to this output folder? "
                           "Rerun the cohort")
        else:
            r.update(_headline(metrics))
            r["status"] = _status_of(metrics)
            r["warnings"] = [str(w) for w in metrics.get("warnings") or []]
            sec = metrics.get("seconds")
            if isinstance(sec, dict):
                r["seconds"] = {k: float(v) for k, v in sec.items()
                                if isinstance(v, (int, float))}
            r["batch"] = ((metrics.get("cohort") or {}).get("batch") or {}).get("index",
                                                                               r["batch"])
        fixed.append(r)
    return fixed


def _merge(args, out, world, subjects, input_desc, options, workers, t0):
    """Rank 0: read every rank's records, write summary.csv/json, report.md/png, print."""
    import torch
    records, processed, interrupted = [], 0, False
    for r in range(world):
        with open(_rank_file(out, r, world)) as fh:
            part = json.load(fh)
        records += part["records"]
        processed += part["processed"]
        interrupted |= bool(part["interrupted"])
    ids = [r["id"] for r in records]
    if sorted(ids) != sorted(s.id for s in subjects) or len(set(ids)) != len(ids):
        raise RuntimeError("internal error: the ranks' subjects do not cover the cohort "
                           "exactly once")
    records = reconcile(records, out, options)
    wall = time.perf_counter() - t0
    meta = cohort_stats(records, wall, processed)
    meta.update({"input": input_desc, "out": out, "world_size": world, "workers": workers,
                 "batch_size": args.batch_size, "device": args.device,
                 "resume": args.resume, "interrupted": interrupted,
                 "options": options.result_key(),
                 "torch_threads": torch.get_num_threads()})
    write_summary(out, records, meta)
    try:
        write_report(out, records, meta)
    except Exception as exc:          # a report problem must not hide the results
        _err(f"could not write the report ({type(exc).__name__}: {exc})")
    print(format_table(records, meta))
    print(f"summary: {os.path.join(out, 'summary.csv')}  report: "
          f"{os.path.join(out, 'report.md')}", flush=True)
    if interrupted:
        return EXIT_INTERRUPTED
    if meta["failed"]:
        return EXIT_FAILED
    return EXIT_SUSPECT if meta.get("suspect") else EXIT_OK
