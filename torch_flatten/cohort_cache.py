"""The cohort's result cache and resume: content hashes of the inputs, the options
that shape results and the code fingerprint, the mesh cache, whether a subject folder
is a complete result (:func:`subject_status`), the ``cohort`` record of its
metrics.json, and one subject's preparation through the mesh cache
(:func:`prepare_task`).

Shared by the cohort runner (:mod:`torch_flatten.cohort`) and the Dataset side
(:class:`torch_flatten.data.FlattenTransform`), so both cache and resume by one rule.
"""
from __future__ import annotations

import contextlib
import functools
import gzip
import hashlib
import json
import os
import time
import traceback
from dataclasses import dataclass, field

from .subjects import MESH_CACHE

__all__ = ["content_sha256", "subject_hashes", "OUTPUT_MODULES", "code_fingerprint",
           "CohortOptions", "DTYPES", "solver_dtype", "mesh_cache_path", "subject_status",
           "WRITTEN", "written",
           "status_of", "cohort_record", "PrepareTask", "PrepareResult", "prepare_task",
           "warnings_caught", "describe_error"]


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
    """``{"seg", "image", "input"}`` content hashes (``input`` covers both, and the
    landmark when there is one: a point by its value, a mask by its content)."""
    landmark = getattr(subject, "landmark", None)
    mask = landmark if isinstance(landmark, str) else None
    for p, what in ((subject.seg, "segmentation"), (subject.image, "image"),
                    (mask, "landmark mask")):
        if p is not None and not os.path.isfile(p):
            raise FileNotFoundError(f"{p}: {what} file does not exist")
    seg = content_sha256(subject.seg)
    img = content_sha256(subject.image) if subject.image else None
    text = f"seg:{seg};image:{img}"
    if landmark is not None:
        text += f";landmark:{content_sha256(mask) if mask else repr(tuple(landmark))}"
    return {"seg": seg, "image": img, "input": hashlib.sha256(text.encode()).hexdigest()}


# The package modules whose code shapes a subject's outputs (every file of
# docs/outputs.md, metrics.json included): loading, mask, meshing, labelling, the solve,
# the quality check, resampling and the writers, i.e. what torch_flatten.pipeline imports,
# directly or not.  A module belongs here when editing it can change a subject's files;
# editing one makes resume redo finished subjects.  Not here: the cohort runner, its
# cache, summary and command line, the Dataset, phantoms, evaluation, the 2D baseline.
# tests/test_cohort.py checks that every module pipeline imports is listed.
OUTPUT_MODULES = frozenset({
    "_ext.py", "align.py", "energy.py", "errors.py", "flatten.py", "frame.py", "labels.py",
    "local_solve.py", "mask.py", "mat3.py", "newton_system.py",
    "mesh.py", "mesh_io.py", "meshing.py", "metrics.py", "nifti.py", "ops.py", "optim.py",
    "outputs.py", "pipeline.py", "precondition.py", "preview.py", "qc.py", "resample.py",
    "sides.py",
    "step_bound.py", "surface.py", "symmetric_dirichlet.py", "template.py", "threads.py"})


@functools.lru_cache(maxsize=None)
def code_fingerprint(package_dir=None) -> str:
    """sha256 of the package's Python sources that shape a subject's outputs
    (:data:`OUTPUT_MODULES`), so that resume redoes subjects after a change of the
    solver, the labelling or the resampling even without a version bump.  A listed
    module that is missing counts as its own content (``missing``)."""
    root = package_dir or os.path.dirname(os.path.abspath(__file__))
    h = hashlib.sha256()
    for name in sorted(OUTPUT_MODULES):
        try:
            with open(os.path.join(root, name), "rb") as fh:
                digest = hashlib.sha256(fh.read()).digest()
        except FileNotFoundError:
            digest = b"missing"
        h.update(name.encode() + b"\0" + digest)
    return h.hexdigest()


@dataclass
class CohortOptions:
    """Per-subject flattening options shared by a cohort (as
    :func:`torch_flatten.pipeline.flatten_subject`).

    ``solver_options`` are keywords of :func:`torch_flatten.flatten_batch`; its
    ``"dtype"`` (a name of :data:`DTYPES` or a torch dtype, stored as the torch dtype)
    is the solver precision, also :attr:`dtype` by name.

    Raises
    ------
    ArgumentError
        ``solver_options["dtype"]`` is not float32 or float64.
    """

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

    def __post_init__(self):
        # The solver precision lives in solver_options["dtype"] as a torch dtype (what
        # flatten_batch takes); a name ("float32") is accepted and converted.
        opts = dict(self.solver_options)
        if "dtype" in opts:
            opts["dtype"] = solver_dtype(opts["dtype"], "solver_options['dtype']")
        self.solver_options = opts

    @property
    def dtype(self) -> str:
        """The solver precision, ``"float32"`` or ``"float64"`` (the default)."""
        return str(self.solver_options.get("dtype", "torch.float64")).replace("torch.", "")

    def result_key(self) -> dict:
        """Options that change every subject's outputs (not device / workers / batch
        size, which change results only at rounding level; not ``swap_sides``).  The
        solver precision is ``dtype``, always present, so that float32 and float64
        results never pass for each other on resume."""
        from . import __version__
        return {"lam": float(self.lam), "target_tets": int(self.target_tets),
                "label": self.label, "voxel_size": self.voxel_size, "h": self.h,
                "solver_options": {k: self.solver_options[k]
                                   for k in sorted(self.solver_options) if k != "dtype"},
                "dtype": self.dtype,
                "preview": bool(self.preview), "torch_flatten": __version__,
                "mesher": self.mesher,
                "code": code_fingerprint(),
                # Only when set, so results made without a threshold stay valid.
                **({"threshold": float(self.threshold)} if self.threshold is not None
                   else {})}

    def result_hash(self) -> str:
        return hashlib.sha256(json.dumps(self.result_key(), sort_keys=True,
                                         default=str).encode()).hexdigest()


#: Solver precisions by name (the ``--dtype`` choices of the command lines).
DTYPES = ("float32", "float64")


def solver_dtype(value, name="dtype"):
    """The torch dtype of a solver precision given as a name (``"float32"``,
    ``"float64"``) or a torch dtype.

    Raises
    ------
    ArgumentError
        ``value`` is neither float32 nor float64 (``name`` names the argument).
    """
    import torch

    from .errors import ArgumentError
    if isinstance(value, str) and value in DTYPES:
        return getattr(torch, value)
    if value in (torch.float32, torch.float64):
        return value
    raise ArgumentError(name, f"must be one of {', '.join(DTYPES)} (or the torch dtype), "
                              f"got {value!r}")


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


# Record statuses of a subject whose outputs were written: plausible, or flagged by
# torch_flatten.qc (its folder is complete, the reasons are in its metrics.json).
WRITTEN = ("ok", "suspect")


def written(rec) -> bool:
    """Does this summary record's subject have a complete output folder?"""
    return rec["status"] in WRITTEN


def status_of(metrics) -> str:
    """``ok`` or ``suspect``, from a subject's metrics.json (results written before the
    quality check existed are ``ok``)."""
    return "suspect" if (metrics or {}).get("status") == "suspect" else "ok"


def cohort_record(hashes, options, *, sid=None, swap=None, batch=None) -> dict:
    """The ``cohort`` record of a subject's metrics.json, which :func:`subject_status`
    checks on resume: the inputs' content hashes (:func:`subject_hashes`) and the
    result-affecting options with their hash; the cohort runner adds the subject id,
    whether its sides were swapped, and its batch (``{"index", "members",
    "solve_seconds"}``)."""
    rec = {} if sid is None else {"id": sid}
    rec.update({"input_sha256": hashes["input"], "seg_sha256": hashes["seg"],
                "image_sha256": hashes["image"], "options": options.result_key(),
                "options_sha256": options.result_hash()})
    if swap is not None:
        rec["swap_sides"] = bool(swap)
    if batch is not None:
        rec["batch"] = batch
    return rec


@dataclass
class PrepareTask:
    """One subject to prepare (load .. tets) by :func:`prepare_task`.

    Attributes
    ----------
    id : subject id (for messages).
    seg, image : input paths (``image`` may be None).
    options : the :class:`CohortOptions`.
    cache : mesh cache entry (:func:`mesh_cache_path`), or None for no cache.
    fallback_mesh : a finished subject's ``mesh.npz``, used when the cache entry is
        missing (so a done subject's batch is solved on its own mesh again).
    mesh_options : extra keywords of the mesher (e.g. ``num_threads`` for fTetWild).
    landmark : the subject's landmark (:class:`~torch_flatten.subjects.Subject`): a
        world-mm point, a mask path (its centroid is taken), or None.
    """

    id: str
    seg: str
    image: str | None
    options: CohortOptions
    cache: str | None = None
    fallback_mesh: str | None = None
    mesh_options: dict = field(default_factory=dict)
    landmark: tuple | str | None = None


@dataclass
class PrepareResult:
    """What :func:`prepare_task` returns: ``prepared`` (a
    :class:`~torch_flatten.pipeline.PreparedSubject`) when ``ok``, else ``error`` (and
    the ``traceback``); ``notes`` name cache entries that were replaced."""

    id: str
    ok: bool
    prepared: object = None
    error: str = ""
    notes: list = field(default_factory=list)
    seconds: float = 0.0
    traceback: str = ""


def prepare_task(task: PrepareTask) -> PrepareResult:
    """Prepare one subject (load .. tets), with the mesh cache.  Never raises.

    A cache entry that cannot be read or used (a bad mesh, one that does not lie on the
    segmentation) counts as a miss: the subject is meshed again, the entry replaced, and
    a note naming the cache file is returned (the runner prints it)."""
    from .mesh_io import load_cached_mesh, load_mesh, save_mesh
    from .pipeline import prepare_subject

    sid, seg, image, opts = task.id, task.seg, task.image, task.options
    cache, fallback_mesh, mesh_options = task.cache, task.fallback_mesh, task.mesh_options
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
                notes.append(f"{cache}: unusable cached mesh ({describe_error(exc)}); "
                             "meshing again and replacing it")
                mesh = None
        if mesh is None and fallback_mesh and os.path.isfile(fallback_mesh):
            verts, tets = load_mesh(fallback_mesh)
            mesh, info, src = (verts, tets), {"source": "subject mesh.npz"}, "subject"
        kw = {"threshold": opts.threshold} if opts.threshold is not None else {}
        if task.landmark is not None:
            from .pipeline import landmark_from_mask
            kw["landmark"] = (landmark_from_mask(task.landmark)
                              if isinstance(task.landmark, str) else task.landmark)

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
            first = describe_error(exc)
            mesh, src = None, None
            prep = prepare(None)
            notes.append(f"{cache}: cached mesh does not fit this subject ({first}); "
                         "meshed again and replaced it")
        if mesh is None:
            info = dict(prep.mesh_info)
            if cache:
                os.makedirs(os.path.dirname(cache), exist_ok=True)
                import numpy as np
                save_mesh(cache, prep.verts, prep.tets, info=np.array(json.dumps(info)))
            src = "new"
        prep.mesh_info = {**(info or {}), "cache": src,
                          "cache_file": os.path.basename(cache) if cache else None}
        return PrepareResult(sid, True, prepared=prep, notes=notes,
                             seconds=time.perf_counter() - t0)
    except Exception as exc:  # one bad subject never stops the cohort
        return PrepareResult(sid, False, error=describe_error(exc), notes=notes,
                             traceback=traceback.format_exc(limit=6),
                             seconds=time.perf_counter() - t0)


@contextlib.contextmanager
def warnings_caught():
    """Record the warnings raised inside instead of printing them (the pipeline puts
    its own into metrics.json)."""
    import warnings
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        yield w


def describe_error(exc) -> str:
    """An exception as one line for a summary: the message alone for the errors that
    name their file (InputError, OutputDirError), else ``<type>: <message>``."""
    msg = str(exc).strip().replace("\n", " ")
    name = type(exc).__name__
    return msg if name in ("InputError", "OutputDirError") else f"{name}: {msg}"
