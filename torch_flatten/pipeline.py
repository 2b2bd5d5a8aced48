"""One subject, end to end: NIfTI segmentation (+ image) in, flattened outputs out.

Stages (each timed, reported through ``progress`` and in ``metrics.json["seconds"]``):
``load`` (read and validate the NIfTI files), ``mask`` (label choice, largest component,
holes, field-of-view cut, h from the distance transform), ``surface`` (0 with the
default mesher), ``tets`` (:func:`torch_flatten.meshing.mesh_mask`), ``labels`` and ``solve`` (:func:`torch_flatten.flatten_mesh`),
``resample`` (template image, mask, labels; coordinates back on the input grid),
``write``.  ``mesh`` is ``mask + surface + tets`` (the contract's name), ``total`` all.
The output files are described in docs/outputs.md.

Reproducibility: the default lattice mesher is deterministic, so the same NIfTI gives the
same mesh and the same outputs on CPU.  fTetWild (``mesher="ftetwild"``) is not
reproducible run to run; the mesh used is always written as ``mesh.npz``, and passing it
back (``mesh=`` / ``--mesh``) skips meshing.

The output folder is checked before any work (it must be creatable, or empty, or with
``force`` hold a previous torch_flatten result and nothing else; never an input's folder
or the working directory).  The subject is written into a temporary sibling folder and
renamed into place at the end: a failure leaves nothing half-written, and a failed write
raises :class:`~torch_flatten.outputs.OutputWriteError` naming the file and the cause.

For cohorts the work is split in stages that can run in different places:
:func:`prepare_subject` (load .. tets: CPU-bound, returns a picklable
:class:`PreparedSubject`, run it in a process pool), the solve (one
:func:`torch_flatten.flatten_batch` over many prepared subjects on the device) and
:func:`finish_subject` (:func:`resample_subject`, the quality check,
:func:`subject_metrics`, :func:`write_subject`).  :func:`flatten_subject` is exactly
``prepare_subject`` + ``flatten_mesh`` + ``finish_subject``.

A ``landmark`` (world mm, e.g. the cord insertion; :func:`landmark_from_mask` turns a mask
into one) fixes the flat map's in-plane rotation (docs/frame.md).
"""
from __future__ import annotations

import inspect
import os
import time
import warnings
from dataclasses import dataclass, field

import numpy as np
import torch

from . import mesh_io, meshing, qc
from .errors import ArgumentError, InputError, SideLabelError
from .flatten import check_device
from .frame import LANDMARK_REACH_MM, check_landmark
from .outputs import (OUTPUT_FILES, RESULT_KEY, check_output_dir, remove_stale_stages,
                      result_marker, staged_output_dir, write_json, write_nifti,
                      write_preview)
from .labels import VOXEL_LABELS  # noqa: F401 (flat_labels values, docs/outputs.md)
from .mask import half_height_from_mask, preprocess_mask, select_label
from .mesh import boundary_faces
from .mesh_io import write_vtu
from .nifti import Volume, load_image, load_nifti, load_segmentation, voxel_sizes
from .preview import write_side_preview
from .sides import image_side_evidence
from .resample import FlatMap

__all__ = ["flatten_subject", "prepare_subject", "finish_subject", "resample_subject",
           "subject_metrics", "write_subject", "landmark_from_mask", "PreparedSubject",
           "ResampledSubject", "STAGES", "OUTPUT_FILES"]

STAGES = ("load", "mask", "surface", "tets", "labels", "solve", "resample", "write")


class _Progress:
    """Calls a ``progress`` callback: ``(stage, seconds, message)`` when a stage ends and,
    when the callback takes an ``event`` keyword, ``(stage, 0.0, message, event="start")``
    when it starts (``event="end"`` on the end calls)."""

    def __init__(self, callback):
        self.callback = callback
        self.events = callback is not None and _takes_event(callback)

    def start(self, stage, msg=""):
        if self.events:
            self.callback(stage, 0.0, msg, event="start")

    def end(self, stage, seconds, msg=""):
        if self.callback is None:
            return
        if self.events:
            self.callback(stage, seconds, msg, event="end")
        else:
            self.callback(stage, seconds, msg)


def _takes_event(callback):
    try:
        params = inspect.signature(callback).parameters.values()
    except (TypeError, ValueError):
        return False
    return any((p.name == "event" and p.kind != p.POSITIONAL_ONLY) or p.kind == p.VAR_KEYWORD
               for p in params)


def _inputs(seg, image, mesh):
    """The input files an output folder must never replace."""
    files = {"segmentation": seg, "image": image, "mesh": mesh}
    return {k: os.fspath(v) for k, v in files.items() if isinstance(v, (str, os.PathLike))}


def _mesh_input(mesh, mask_world_lo, mask_world_hi, seg_path):
    """(verts, tets, source) from a path (.npz / .vtu), a (verts, tets) pair or a dict,
    checked to lie on the segmentation (bounding boxes overlap, world mm)."""
    if isinstance(mesh, (str, os.PathLike)):
        verts, tets = mesh_io.load_mesh(mesh)
        src, where = f"file:{os.fspath(mesh)}", os.fspath(mesh)
    elif isinstance(mesh, dict):
        verts, tets = np.asarray(mesh["verts"], np.float64), np.asarray(mesh["tets"], np.int64)
        src, where = "given", "mesh"
    else:
        verts, tets = mesh[0], mesh[1]
        verts = np.asarray(verts.cpu() if isinstance(verts, torch.Tensor) else verts, np.float64)
        tets = np.asarray(tets.cpu() if isinstance(tets, torch.Tensor) else tets, np.int64)
        src, where = "given", "mesh"
    if verts.ndim != 2 or verts.shape[1] != 3 or tets.ndim != 2 or tets.shape[1] != 4:
        raise InputError(where, f"mesh arrays have shapes {verts.shape}, {tets.shape}")
    lo, hi = verts.min(0), verts.max(0)
    overlap = np.minimum(hi, mask_world_hi) - np.maximum(lo, mask_world_lo)
    if np.any(overlap <= 0):
        raise InputError(where, f"mesh (bounding box {np.round(lo, 1).tolist()} .. "
                                f"{np.round(hi, 1).tolist()} mm) does not lie on the "
                                f"segmentation {seg_path} (mask box {np.round(mask_world_lo, 1).tolist()}"
                                f" .. {np.round(mask_world_hi, 1).tolist()} mm, world)")
    return verts, tets, src


def _mask_world_box(mask, affine):
    ijk = np.argwhere(mask)
    lo, hi = ijk.min(0) - 0.5, ijk.max(0) + 0.5
    corners = np.array(np.meshgrid(*zip(lo, hi), indexing="ij")).reshape(3, -1).T
    w = corners @ affine[:3, :3].T + affine[:3, 3]
    return w.min(0), w.max(0)


@dataclass
class PreparedSubject:
    """A subject after load, mask, surface and tets (:func:`prepare_subject`); picklable.

    Attributes
    ----------
    seg_path, image_path : the input files (``image_path`` None without an image).
    label : the placenta label used (None: any non-zero voxel).
    threshold : the probability-map cut used (None: a labelmap).
    shape3 : input grid shape; affine : (4, 4) voxel -> world mm; header : the
        segmentation's nibabel header (copied into ``coords.nii.gz``).
    mask : (X, Y, Z) bool, the cleaned placenta mask.
    raw_voxels, n_components, dropped_voxels : mask bookkeeping for metrics.json.
    h : template half height (mm); h_source ``"given"`` or ``"edt_p95"``.
    verts : (N, 3) float64 world mm; tets : (K, 4) int64, the mesh to solve on.
    mesh_info : how the mesh was made (``source``, the mesher's settings and quality).
    seconds : per stage (``load``, ``mask``, ``surface``, ``tets``).
    notes : warnings collected so far.
    image : the loaded image :class:`~torch_flatten.nifti.Volume`, or None when it was
        not kept (``keep_image=False``: :func:`finish_subject` reads ``image_path`` again,
        which keeps pool results small for 4D series).
    image_frames : number of frames of the image (0 without one).
    cut_vertices : (M,) int64 indices into ``verts`` of the boundary vertices on the
        field-of-view cut (they become rim); empty when the volume does not cut it.
    fov_cut : :func:`torch_flatten.mask.fov_cut` of the mask (``voxels``,
        ``area_mm2``, ``share``).
    landmark : (3,) world mm that fixes the in-plane frame (docs/frame.md), or None.
    """

    seg_path: str
    image_path: object
    label: object
    shape3: tuple
    affine: np.ndarray
    header: object
    mask: np.ndarray
    raw_voxels: int
    n_components: int
    dropped_voxels: int
    h: float
    h_source: str
    verts: np.ndarray
    tets: np.ndarray
    mesh_info: dict
    seconds: dict
    notes: list = field(default_factory=list)
    image: object = None
    image_frames: int = 0
    threshold: object = None
    cut_vertices: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    fov_cut: dict = field(default_factory=dict)
    landmark: object = None

    @property
    def zooms(self) -> np.ndarray:
        return voxel_sizes(self.affine)

    @property
    def voxel_min(self) -> float:
        return float(self.zooms.min())

    def input_files(self) -> dict:
        """``{what: path}`` of the input files (segmentation, image, mesh file)."""
        src = str(self.mesh_info.get("source", ""))
        mesh = src[len("file:"):] if src.startswith("file:") else None
        return _inputs(self.seg_path, self.image_path, mesh)

    def solver_input(self) -> dict:
        """The mesh entry for :func:`torch_flatten.flatten_batch` (``verts``, ``tets``,
        ``h``, ``voxel_size``, ``rim_vertices`` and ``landmark`` when there is one),
        exactly what :func:`flatten_subject` solves."""
        # A given h is used as is; the distance-transform estimate only starts the fit
        # (h is solved for jointly with the vertices).
        key = "h" if self.h_source == "given" else "h_init"
        inp = {"verts": self.verts, "tets": self.tets, key: self.h,
               "voxel_size": self.voxel_min, "rim_vertices": self.cut_vertices}
        if self.landmark is not None:
            inp["landmark"] = self.landmark
        return inp


def prepare_subject(seg, image=None, *, label=None, threshold=None, target_tets=6500,
                    mesh=None, h=None, progress=None, mesh_options=None, keep_image=True,
                    mesher=meshing.DEFAULT_METHOD, landmark=None):
    """Load, validate, clean the mask and mesh one subject (the CPU-bound stages).

    Parameters are those of :func:`flatten_subject` (``mesher`` and ``mesh_options`` go
    to :func:`torch_flatten.meshing.mesh_mask`); ``keep_image=False`` validates the
    image but does not keep its voxels in the result (read again when finishing).

    Returns
    -------
    :class:`PreparedSubject`

    Raises
    ------
    InputError : a problem with an input file (names the file).
    ArgumentError : ``landmark`` not three finite numbers, or farther than 20 mm from the
        cleaned mask (checked before meshing).
    """
    landmark = check_landmark(landmark)
    seconds = {}
    notes = []
    prog = _Progress(progress)

    def report(stage, t0, msg=""):
        seconds[stage] = time.perf_counter() - t0
        prog.end(stage, seconds[stage], msg)

    # ---- load --------------------------------------------------------------------
    prog.start("load", f"reading {os.fspath(seg)}"
               + (f" and {os.fspath(image)}" if image is not None else ""))
    t0 = time.perf_counter()
    segv = load_segmentation(seg)
    imgv = load_image(image, segv) if image is not None else None
    zooms = segv.zooms
    vox_min = float(zooms.min())
    report("load", t0, f"{segv.shape3} voxels of {np.round(zooms, 3).tolist()} mm"
           + (f", image with {imgv.n_frames} frame(s)" if imgv is not None else ", no image"))
    # ---- mask --------------------------------------------------------------------
    prog.start("mask", "label choice, clean-up, h from the distance transform")
    t0 = time.perf_counter()
    raw = select_label(segv, label, threshold=threshold, notes=notes)
    prep = preprocess_mask(raw, zooms, segv.path)
    for w in notes + list(prep.warnings):       # select_label's notes, then the clean-up's
        warnings.warn(f"{segv.path}: {w}", stacklevel=2)
    notes.extend(prep.warnings)
    h_source = "given" if h is not None else "edt_p95"
    h_mm = float(h) if h is not None else half_height_from_mask(prep.mask, zooms)
    if landmark is not None:
        _check_landmark_near(landmark, prep.mask, segv.affine, segv.path)
    report("mask", t0, f"{int(prep.mask.sum())} voxels, {prep.n_components} piece(s), "
                       f"h = {h_mm:.2f} mm")
    # ---- surface + tets ----------------------------------------------------------
    if mesh is None:
        # The lattice mesher works from the mask directly; fTetWild's marching-cubes
        # surface is made inside mesh_mask, so "surface" is part of "tets" here.
        prog.start("surface", "none of its own: part of meshing")
        report("surface", time.perf_counter(), "part of tets")
        prog.start("tets", f"meshing ({mesher}), about {int(target_tets)} tets")
        t0 = time.perf_counter()
        verts, tets, tinfo = meshing.mesh_mask(prep.mask, segv.affine,
                                               target_tets=target_tets, method=mesher,
                                               path=segv.path, **dict(mesh_options or {}))
        cut = np.asarray(tinfo.pop("cut_vertices"), np.int64)
        mesh_info = {"source": mesher, **tinfo}
        report("tets", t0, f"{len(tets)} tets, {len(verts)} vertices (spacing "
                           f"{tinfo['spacing_mm']:.2f} mm, min dihedral "
                           f"{tinfo['min_dihedral_deg']:.1f} deg)")
    else:
        prog.start("tets", "reading the given mesh")
        t0 = time.perf_counter()
        lo, hi = _mask_world_box(prep.mask, segv.affine)
        verts, tets, src = _mesh_input(mesh, lo - 2 * vox_min, hi + 2 * vox_min, segv.path)
        mesh_info = {"source": src}
        cut = np.zeros(0, np.int64)
        if prep.cut.get("voxels"):
            cut, area = _given_mesh_cut(verts, tets, segv, src)
            mesh_info["cut_area_mm2"] = area
        seconds["surface"] = 0.0
        report("tets", t0, f"given mesh: {len(tets)} tets, {len(verts)} vertices")
    mesh_info["cut_vertices"] = int(len(cut))
    return PreparedSubject(
        seg_path=segv.path, image_path=imgv.path if imgv is not None else None, label=label,
        shape3=tuple(segv.shape3), affine=np.asarray(segv.affine, np.float64),
        header=segv.header, mask=prep.mask, raw_voxels=int(raw.sum()),
        n_components=int(prep.n_components), dropped_voxels=int(prep.dropped_voxels),
        h=h_mm, h_source=h_source, verts=np.asarray(verts, np.float64),
        tets=np.asarray(tets, np.int64), mesh_info=mesh_info, seconds=seconds, notes=notes,
        image=imgv if keep_image else None,
        image_frames=(imgv.n_frames if imgv is not None else 0), threshold=threshold,
        cut_vertices=cut, fov_cut=dict(prep.cut), landmark=landmark)


def _check_landmark_near(landmark, mask, affine, seg_path):
    """Refuse, before meshing, a landmark far from the cleaned mask (the solver refuses
    one more than 20 mm from the mesh; the mask's voxel centres lie within a voxel of it)."""
    world = np.argwhere(mask) @ affine[:3, :3].T + affine[:3, 3]
    d = float(np.sqrt(((world - landmark) ** 2).sum(1)).min())
    reach = LANDMARK_REACH_MM + float(voxel_sizes(affine).max())
    if d > reach:
        raise ArgumentError("landmark", f"{np.round(landmark, 1).tolist()} (world mm) lies "
                                        f"{d:.1f} mm from the placenta in {seg_path}; a "
                                        f"landmark must be within {LANDMARK_REACH_MM:g} mm "
                                        "of it (world mm, the segmentation's space)")


def landmark_from_mask(path) -> np.ndarray:
    """(3,) world mm: the centroid of the non-zero voxels of a NIfTI mask (any grid).

    Raises
    ------
    InputError
        The file cannot be read as a 3D volume (:func:`torch_flatten.nifti.load_nifti`),
        has several frames, or has no non-zero finite voxel.
    """
    vol = load_nifti(path, "landmark mask")
    data = np.asarray(vol.data)
    if data.ndim == 4:
        if data.shape[3] != 1:
            raise InputError(vol.path, f"landmark mask has {data.shape[3]} frames; a 3D mask "
                                       "is needed")
        data = data[..., 0]
    on = np.isfinite(data) & (data != 0)
    if not on.any():
        raise InputError(vol.path, "landmark mask has no non-zero voxel")
    ijk = np.argwhere(on).mean(0)
    return ijk @ vol.affine[:3, :3].T + vol.affine[:3, 3]


def _given_mesh_cut(verts, tets, segv, where):
    """Field-of-view cut vertices of a given mesh, which may hold unused vertices or
    negatively oriented tets: indices into the given ``verts``."""
    from .mesh import TetMesh

    m = TetMesh(verts, tets)
    cut, area = meshing.field_of_view_cut(m.verts, m.tets, segv.affine, segv.shape3)
    inverse = np.flatnonzero(m.vertex_map >= 0)
    return inverse[cut], area


def _swap_sides_command(prepared, out_dir):
    """The torch-flatten command that redoes a subject on its saved mesh with fetal and
    maternal exchanged (the ambiguous-sides hint).  It writes a new folder beside
    ``out_dir``: a folder holding the input mesh is never replaced."""
    out = os.path.abspath(out_dir)
    img = f" --image {prepared.image_path}" if prepared.image_path else ""
    return (f"torch-flatten {prepared.seg_path}{img} --out {out}_swapped --swap-sides "
            f"--mesh {os.path.join(out, 'mesh.npz')}")


@dataclass
class ResampledSubject:
    """A solved subject resampled (:func:`resample_subject`): what the write step writes.

    Attributes
    ----------
    map : the :class:`~torch_flatten.resample.FlatMap` (input grid <-> template grid).
    spacing : template grid spacing (mm).
    image : the image :class:`~torch_flatten.nifti.Volume` resampled, or None (then
        the cleaned mask was).
    flat_image : (X', Y', Z'[, T]) float32; flat_mask, flat_labels : (X', Y', Z') uint8
        (docs/outputs.md).
    coords : (X, Y, Z, 3) float32 template mm of the input voxels (NaN outside the mask);
        coords_info : ``voxels``, ``extrapolated_voxels``, ``max_extrapolation_bary``.
    seconds : time spent.
    """

    map: FlatMap
    spacing: float
    image: object
    flat_image: np.ndarray
    flat_mask: np.ndarray
    flat_labels: np.ndarray
    coords: np.ndarray
    coords_info: dict
    seconds: float


def resample_subject(prepared, result, *, device="cpu", voxel_size=None) -> ResampledSubject:
    """Resample a solved subject: image, mask and labels on the template grid; template
    coordinates on the input grid.

    Parameters
    ----------
    prepared : :class:`PreparedSubject`; result : its
        :class:`~torch_flatten.FlattenResult`.
    device : where the resampling runs; voxel_size : template spacing (mm), default the
        smallest input voxel size.

    Returns
    -------
    :class:`ResampledSubject`
    """
    t0 = time.perf_counter()
    device = str(check_device(device))
    imgv = prepared.image
    if imgv is None and prepared.image_path is not None:
        ref = Volume(np.zeros(prepared.shape3, np.uint8), prepared.affine,
                             prepared.header, prepared.seg_path)
        imgv = load_image(prepared.image_path, ref)
    spacing = float(voxel_size) if voxel_size is not None else prepared.voxel_min
    fmap = FlatMap.from_result(result, prepared.shape3, prepared.affine, spacing=spacing,
                               device=device)
    flat_mask = fmap.flat_mask()
    source = imgv.data if imgv is not None else prepared.mask.astype(np.float32)
    # Interpolate the image only over the placenta (not for the mask itself: its
    # resampled edge is the partial-volume picture of the surface).
    flat_image = fmap.to_template(source, order=1,
                                  mask=prepared.mask if imgv is not None else None)
    flat_labels = fmap.flat_labels()
    coords, cinfo = fmap.coords(prepared.mask)
    return ResampledSubject(map=fmap, spacing=spacing, image=imgv, flat_image=flat_image,
                            flat_mask=flat_mask, flat_labels=flat_labels, coords=coords,
                            coords_info=cinfo, seconds=time.perf_counter() - t0)


def subject_metrics(prepared, result, resampled, report, *, device, notes,
                    extra_metrics=None) -> dict:
    """The ``metrics.json`` of a subject (docs/outputs.md), ``seconds`` not yet included.

    ``report`` is the :class:`~torch_flatten.qc.QCReport` of the result; ``notes`` the
    warnings collected.
    """
    imgv, fmap = resampled.image, resampled.map
    metrics = {RESULT_KEY: result_marker("subject"), "status": report.status, **result.metrics}
    metrics["solver_seconds"] = dict(result.metrics.get("seconds", {}))
    metrics.update({
        "inputs": {"segmentation": os.path.abspath(prepared.seg_path),
                   "image": os.path.abspath(imgv.path) if imgv is not None else None,
                   "label": prepared.label, "threshold": prepared.threshold,
                   "shape": list(prepared.shape3),
                   "voxel_size_mm": prepared.zooms.tolist(), "affine": prepared.affine.tolist(),
                   "frames": imgv.n_frames if imgv is not None else 0},
        "mask": {"voxels": int(prepared.mask.sum()), "raw_voxels": prepared.raw_voxels,
                 "components": prepared.n_components,
                 "dropped_voxels": prepared.dropped_voxels},
        "mesh": prepared.mesh_info, "device": device,
        # A distance-transform h only starts the joint fit (solver's h_fitted / h_start_mm).
        "h_source": (f"fitted from {prepared.h_source} {prepared.h:.2f} mm"
                     if result.metrics.get("h_fitted") else prepared.h_source),
        "template": {"shape": list(fmap.template_shape), "spacing_mm": resampled.spacing,
                     "affine": fmap.template_affine.tolist(),
                     "voxels_inside": int(resampled.flat_mask.sum())},
        "coords": resampled.coords_info, "qc": report.to_dict(), "warnings": notes,
    })
    metrics["mesh"]["fov_cut"] = dict(prepared.fov_cut)
    if extra_metrics:
        metrics.update(extra_metrics)
    return metrics


def write_subject(prepared, result, resampled, metrics, out_dir, *, force=False,
                  preview=True, seconds=None, started_at=None):
    """Write a resampled subject's outputs (docs/outputs.md) into ``out_dir``, staged.

    Parameters
    ----------
    prepared, result, resampled : the subject (:class:`PreparedSubject`, its
        :class:`~torch_flatten.FlattenResult`, :class:`ResampledSubject`).
    metrics : :func:`subject_metrics`; ``metrics["seconds"]`` is added here, from
        ``seconds`` (per stage) with ``write``, ``mesh`` and ``total`` filled in.
    out_dir, force, preview : as :func:`flatten_subject`.
    started_at : ``time.perf_counter()`` when the subject's work began (for
        ``seconds.total``); default: now, less the stage times in ``seconds``.

    Returns
    -------
    dict as :func:`flatten_subject` (without ``result`` and ``map``).
    """
    t0 = time.perf_counter()
    seconds = dict(seconds or {})
    if started_at is None:
        started_at = t0 - sum(float(seconds.get(k, 0.0)) for k in STAGES[:-1])
    res, fmap, imgv = result, resampled.map, resampled.image
    sides = res.metrics.get("sides", {})
    tr = None
    if imgv is not None and imgv.data.ndim == 4:
        z = imgv.header.get_zooms()
        tr = float(z[3]) if len(z) > 3 else None
    with staged_output_dir(out_dir, force, prepared.input_files()) as stage:
        p = lambda name: os.path.join(stage, name)  # noqa: E731
        write_nifti(p("flat_image.nii.gz"), resampled.flat_image, fmap.template_affine, tr=tr)
        write_nifti(p("flat_mask.nii.gz"), resampled.flat_mask, fmap.template_affine,
                    dtype=np.uint8)
        write_nifti(p("flat_labels.nii.gz"), resampled.flat_labels, fmap.template_affine,
                    dtype=np.uint8)
        write_nifti(p("coords.nii.gz"), resampled.coords, prepared.affine, prepared.header,
                    intent="vector")
        point = {"labels": np.asarray(res.labels, np.int32)}
        cell = {"distortion": np.asarray(res.per_tet_distortion, np.float64),
                "log2_detJ": np.asarray(res.log2_detJ, np.float64)}
        write_vtu(p("mesh_original.vtu"), res.rest_verts, res.tets,
                  {**point, "flat_coords": res.verts}, cell)
        write_vtu(p("mesh_flat.vtu"), res.verts, res.tets,
                  {**point, "original_coords": res.rest_verts}, cell)
        mesh_io.save_mesh(p("mesh.npz"), res.rest_verts, res.tets)
        if preview:
            title = (f"{os.path.basename(prepared.seg_path)}: {metrics['n_tets']} tets, "
                     f"{metrics['iterations']} it, distortion above min "
                     f"{metrics['distortion_above_min']:.3f}, template distance p95 "
                     f"{metrics['template_distance_vox']['p95']:.2f} vox")
            write_preview(p("preview.png"), resampled.flat_image, resampled.flat_mask,
                          resampled.flat_labels, fmap.template_affine, res.h,
                          res.per_tet_distortion, res.log2_detJ, title=title,
                          mask_only=imgv is None)
            status = metrics.get("status", "ok")
            stamp = ("SUSPECT" if status == "suspect" else
                     "AMBIGUOUS" if sides.get("ambiguous") and not sides.get("swapped")
                     and sides.get("settled_by") != "image" else None)
            write_side_preview(p("sides.png"), imgv.data if imgv is not None else None,
                               prepared.mask, prepared.affine, res.rest_verts,
                               boundary_faces(res.tets), res.labels, stamp=stamp,
                               title=f"{os.path.basename(prepared.seg_path)}: sides on the "
                                     f"input grid ({status})")
        seconds["write"] = time.perf_counter() - t0
        seconds["mesh"] = seconds["mask"] + seconds.get("surface", 0.0) + seconds["tets"]
        seconds["total"] = time.perf_counter() - started_at
        metrics["seconds"] = {k: float(seconds.get(k, 0.0)) for k in
                              STAGES + ("mesh", "total")}
        write_json(p("metrics.json"), metrics)
        files = sorted(f for f in os.listdir(stage) if f in OUTPUT_FILES)
    return {"out_dir": os.path.abspath(out_dir), "files": files, "metrics": metrics,
            "seconds": metrics["seconds"], "warnings": metrics.get("warnings", [])}


def finish_subject(prepared, result, out_dir, *, device="cpu", voxel_size=None, force=False,
                   preview=True, progress=None, solve_seconds=None, extra_metrics=None,
                   swap_hint=None, started_at=None):
    """Resample, check and write one solved subject (the last stages of
    :func:`flatten_subject`): :func:`resample_subject`, the quality check,
    :func:`subject_metrics` and :func:`write_subject`.

    Parameters
    ----------
    prepared : :class:`PreparedSubject` from :func:`prepare_subject`.
    result : its :class:`~torch_flatten.FlattenResult` (from ``flatten_mesh`` or one entry
        of ``flatten_batch`` over ``prepared.solver_input()``).
    out_dir, device, voxel_size, force, preview, progress : as :func:`flatten_subject`.
    solve_seconds : seconds of labels + solve charged to this subject (default: the
        solver's own total; in a batch pass this subject's share).
    extra_metrics : dict merged into metrics.json (e.g. a cohort's bookkeeping).
    swap_hint : what the ambiguous-sides warning tells the user to do (default: the
        ``torch-flatten ... --swap-sides --mesh`` command for this subject).
    started_at : ``time.perf_counter()`` when the subject's work began (for
        ``seconds.total``); default: the stage times added up.

    Returns
    -------
    dict as :func:`flatten_subject`.
    """
    t_fin = time.perf_counter()
    device = str(check_device(device))
    remove_stale_stages(out_dir)
    check_output_dir(out_dir, force, prepared.input_files())
    prog = _Progress(progress)
    res = result
    seconds = dict(prepared.seconds)
    notes = list(prepared.notes)
    sides = res.metrics.get("sides", {})
    s_solver = dict(res.metrics.get("seconds", {}))
    t_flat = float(solve_seconds) if solve_seconds is not None else float(s_solver.get("total", 0.0))
    seconds["labels"] = float(s_solver.get("labels", 0.0))
    seconds["solve"] = max(t_flat - seconds["labels"], 0.0)
    if started_at is None:
        started_at = t_fin - sum(float(seconds.get(k, 0.0)) for k in STAGES[:4]) - t_flat
    if progress is not None:
        counts = np.bincount(np.asarray(res.labels), minlength=4)
        prog.end("labels", seconds["labels"], f"{counts[1]} fetal, {counts[2]} maternal, "
                                              f"{counts[3]} rim vertices")
        prog.end("solve", seconds["solve"], f"{res.iterations} iterations, "
                 f"{'converged' if res.converged else 'NOT converged'} "
                 f"({res.metrics.get('stop_reason', '')}), |grad| {res.grad_norm:.2g}")
    # ---- resample ------------------------------------------------------------------
    prog.start("resample", "template image, mask and labels; coordinates on the input grid")
    rs = resample_subject(prepared, res, device=device, voxel_size=voxel_size)
    seconds["resample"] = rs.seconds
    cinfo = rs.coords_info
    prog.end("resample", rs.seconds, f"template {rs.map.template_shape} at {rs.spacing:g} mm, "
                                     f"{int(rs.flat_mask.sum())} voxels inside; "
                                     f"{cinfo['extrapolated_voxels']} of {cinfo['voxels']} "
                                     "input voxels extrapolated")
    # ---- quality control -----------------------------------------------------------
    imgv = rs.image
    if (sides.get("ambiguous") and not sides.get("swapped")
            and not _image_settles(prepared, res, imgv)):
        msg = (f"the fetal/maternal choice is ambiguous (convex-hull area share "
               f"{sides['maternal_hull_share']:.2f} maternal vs {sides['fetal_hull_share']:.2f} "
               "fetal): check sides.png; if the placenta is upside down, "
               + (swap_hint or "rerun " + _swap_sides_command(prepared, out_dir)))
        notes.append(msg)
        warnings.warn(f"{prepared.seg_path}: {msg}", stacklevel=2)
    frame_note = (res.metrics.get("frame") or {}).get("note")
    if frame_note:
        notes.append(frame_note)
        warnings.warn(f"{prepared.seg_path}: {frame_note}", stacklevel=2)
    report = _quality(prepared, res, imgv, notes)
    # ---- write ---------------------------------------------------------------------
    prog.start("write", f"to {out_dir}")
    metrics = subject_metrics(prepared, res, rs, report, device=device, notes=notes,
                              extra_metrics=extra_metrics)
    out = write_subject(prepared, res, rs, metrics, out_dir, force=force, preview=preview,
                        seconds=seconds, started_at=started_at)
    prog.end("write", out["seconds"]["write"], f"{len(out['files'])} files in {out_dir}")
    return {**out, "warnings": notes, "result": res, "map": rs.map}


def _side_evidence(prepared, res, imgv):
    """The image's word on the side labels (cached in ``res.metrics["sides"]``), or None
    without an image or with labels given by the user."""
    sides = res.metrics.get("sides", {})
    if imgv is None or sides.get("source") == "given":
        return None
    if "image_evidence" not in sides:
        sides["image_evidence"] = image_side_evidence(
            res.rest_verts, boundary_faces(res.tets), res.labels, imgv.data,
            prepared.affine, prepared.voxel_min)
    return sides["image_evidence"]


def _image_settles(prepared, res, imgv):
    ev = _side_evidence(prepared, res, imgv)
    return ev is not None and ev["agrees"] is True


def _quality(prepared, res, imgv, notes):
    """:func:`torch_flatten.qc.assess` of a solved subject, with the image's independent
    word on the sides when there is an image (:func:`torch_flatten.sides.image_side_evidence`:
    a disagreement with the geometric vote makes the result suspect).  A suspect result
    adds a warning to ``notes`` (and warns) that names the reasons."""
    h_edt = prepared.h if prepared.h_source != "given" else None
    report = qc.assess(res, voxel_size=prepared.voxel_min, h_edt_mm=h_edt)
    ev = _side_evidence(prepared, res, imgv)
    if ev is not None:
        report.checks["image_side_contrast"] = ev["contrast"]
        if ev["agrees"] is True and "side_margin_min" in report.failed:
            # A close geometric vote that the image confirms is settled.
            i = report.failed.index("side_margin_min")
            del report.failed[i], report.reasons[i]
            res.metrics["sides"]["settled_by"] = "image"
            if not report.failed:
                report.status = "ok"
        if ev["agrees"] is False:
            report.status = "suspect"
            report.failed.append("image_side_evidence")
            report.reasons.append(
                f"the image disagrees with the side vote: just outside the fetal side it is "
                f"darker ({ev['fetal_median']:.3g}) than outside the maternal side "
                f"({ev['maternal_median']:.3g}), where amniotic fluid (bright) should face "
                "the fetal side and the uterine wall the maternal; the placenta may be "
                "upside down")
    if report.status != "ok":
        msg = ("suspect result, do not use it without a look at sides.png and preview.png: "
               + "; ".join(report.reasons))
        notes.append(msg)
        warnings.warn(f"{prepared.seg_path}: {msg}", stacklevel=3)
    return report


def refuse_clipped(exc, seg):
    """Raise :class:`InputError` for ``seg`` when side labelling failed on a scan clipped
    by the field of view (``exc.cut_share > 0``): the input, not the mesh, is the
    problem.  Returns otherwise."""
    if exc.cut_share > 0:
        raise InputError(seg, f"too little of the placenta lies inside the field of view "
                              f"({exc.cut_share:.0%} of its surface is cut by the volume's "
                              f"border) to tell its fetal and maternal sides; {exc}") from exc


def flatten_subject(seg, image=None, out_dir=None, *, label=None, threshold=None,
                    device="cpu", lam=1.0, target_tets=6500, voxel_size=None, force=False,
                    mesh=None, h=None, progress=None, solver_options=None, mesh_options=None,
                    preview=True, mesher=meshing.DEFAULT_METHOD, landmark=None):
    """Flatten one subject: segmentation (+ image) NIfTI in, the outputs of
    docs/outputs.md in ``out_dir``.

    ``prepare_subject`` + :func:`torch_flatten.flatten_mesh` + ``finish_subject``.

    Parameters
    ----------
    seg : path of the segmentation NIfTI (labelmap, 3D).
    image : optional path of the image on the same grid (3D or 4D); without it the
        (cleaned) placenta mask itself is resampled as ``flat_image``.
    out_dir : output folder; absent (its parent is created) or empty, or with ``force``
        a previous torch_flatten result (its ``metrics.json`` carries the
        ``"torch_flatten"`` marker and it holds only :data:`OUTPUT_FILES`).  A folder that
        is, holds or lies above an input, or holds the working directory, is never
        replaced.  Checked before any work.
    label : placenta label value in ``seg`` (default: any non-zero voxel).
    threshold : for a probability-map ``seg``: voxels ``>= threshold`` are placenta
        (:func:`torch_flatten.mask.select_label`).
    device : ``"cpu"`` or ``"cuda"[:n]`` for the solver and the resampling.
    lam : weight of the distortion term.
    target_tets : about how many tets the mesher should make (paper: ~6,500).
    voxel_size : template grid spacing (mm); default the smallest input voxel size.
    force : replace a previous result in ``out_dir`` (see ``out_dir``).
    mesh : a precomputed mesh in world mm (path of a ``mesh.npz`` written by an earlier
        run, a ``.vtu``, a ``(verts, tets)`` pair or a dict): skips surface and meshing.
    h : template half height (mm), fixed; by default h is solved for jointly with the
        vertices, starting from the 95th percentile of the mask's distance transform.
    progress : ``progress(stage, seconds, message)`` called after each stage; a callback
        that takes an ``event`` keyword is also called as ``progress(stage, 0.0, message,
        event="start")`` when a stage starts (and with ``event="end"`` after it).
    solver_options : extra keyword arguments for :func:`torch_flatten.flatten_mesh`
        (``max_iter``, ``tol``, ``method``, ...).
    mesher : ``"lattice"`` (default: deterministic, the same NIfTI gives the same mesh bit
        for bit) or ``"ftetwild"`` (:func:`torch_flatten.meshing.mesh_mask`).
    mesh_options : extra keyword arguments for :func:`torch_flatten.meshing.mesh_mask`
        (lattice: ``sigma_mm``, ``spacing_mm``; ftetwild: ``num_threads``, ``epsilon``).
    preview : write ``preview.png``.
    landmark : (x, y, z) world mm (the segmentation's world space), e.g. the cord
        insertion: it fixes the flat map's in-plane rotation (its flat position lies on
        +x); without it the patient's superior axis points along +y (docs/frame.md).
        Within 20 mm of the placenta.

    Returns
    -------
    dict with ``out_dir``, ``files``, ``metrics`` (as written to metrics.json),
    ``seconds`` (per stage), ``warnings``.

    Raises
    ------
    InputError : a problem with an input file (names the file), including an output
        folder that cannot be used (``OutputDirError``, also a ``ValueError``) and a
        placenta so clipped by the field of view that its sides cannot be told apart.
    ArgumentError : a bad argument value (``device``, ``landmark``, ...).
    OutputWriteError : writing an output file failed (an ``OSError``: disk full, ...);
        nothing was written.
    MeshError / RuntimeError : meshing or solving failed.
    """
    from .flatten import flatten_mesh

    if out_dir is None:
        raise ArgumentError("out_dir", "an output folder is required")
    t_start = time.perf_counter()
    device = str(check_device(device))
    landmark = check_landmark(landmark)
    remove_stale_stages(out_dir)
    check_output_dir(out_dir, force, _inputs(seg, image, mesh))   # fail fast, before any work
    prepared = prepare_subject(seg, image, label=label, threshold=threshold,
                               target_tets=target_tets, mesh=mesh, h=h, progress=progress,
                               mesh_options=mesh_options, keep_image=True, mesher=mesher,
                               landmark=landmark)
    _Progress(progress).start("solve", f"labels and solve, {len(prepared.tets)} tets on "
                                       f"{device}")
    t0 = time.perf_counter()
    inp = prepared.solver_input()
    try:
        res = flatten_mesh(inp["verts"], inp["tets"], labels=None, h=inp.get("h"),
                           h_init=inp.get("h_init"), lam=lam, voxel_size=inp["voxel_size"],
                           rim_vertices=inp["rim_vertices"], landmark=inp.get("landmark"),
                           device=device, **dict(solver_options or {}))
    except SideLabelError as exc:
        refuse_clipped(exc, seg)
        raise
    t_flat = time.perf_counter() - t0
    return finish_subject(prepared, res, out_dir, device=device, voxel_size=voxel_size,
                          force=force, preview=preview, progress=progress,
                          solve_seconds=t_flat, started_at=t_start)
