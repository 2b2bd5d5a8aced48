"""One subject, end to end: NIfTI segmentation (+ image) in, flattened outputs out.

Stages (each timed, reported through ``progress`` and in ``metrics.json["seconds"]``):
``load`` (read and validate the NIfTI files), ``mask`` (label choice, largest component,
holes, smoothing, h from the distance transform), ``surface`` (marching cubes in world
mm), ``tets`` (fTetWild), ``labels`` and ``solve`` (:func:`torch_flatten.flatten_mesh`),
``resample`` (template image, mask, labels; coordinates back on the input grid),
``write``.  ``mesh`` is ``mask + surface + tets`` (the contract's name), ``total`` all.

Reproducibility: fTetWild is not reproducible run to run, so the mesh used is always
written as ``mesh.npz``; passing it back (``mesh=`` / ``--mesh``) skips surface and
meshing and everything after that is deterministic.

The subject is written into a temporary sibling folder and renamed into place at the
end: a failure leaves nothing half-written.
"""
from __future__ import annotations

import os
import time
import warnings

import numpy as np
import torch

from . import imaging
from .imaging import InputError
from .outputs import (staged_output_dir, check_output_dir, write_json, write_nifti,
                      write_preview, write_vtu)
from .resample import FlatMap

__all__ = ["flatten_subject", "STAGES", "OUTPUT_FILES"]

STAGES = ("load", "mask", "surface", "tets", "labels", "solve", "resample", "write")
OUTPUT_FILES = ("flat_image.nii.gz", "flat_mask.nii.gz", "flat_labels.nii.gz",
                "coords.nii.gz", "mesh_original.vtu", "mesh_flat.vtu", "mesh.npz",
                "metrics.json", "preview.png")
# flat_labels voxel values (DESIGN.md); the solver's vertex labels are 0..3.
VOXEL_LABELS = {"fetal": 1, "maternal": 2, "rim": 3, "interior": 4}


def _check_device(device):
    dev = torch.device(device)
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"device {device!r} requested but CUDA is not available here")
    return str(dev)


def _mesh_input(mesh, mask_world_lo, mask_world_hi, seg_path):
    """(verts, tets, source) from a path (.npz / .vtu), a (verts, tets) pair or a dict,
    checked to lie on the segmentation (bounding boxes overlap, world mm)."""
    if isinstance(mesh, (str, os.PathLike)):
        verts, tets = imaging.load_mesh(mesh)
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


def flatten_subject(seg, image=None, out_dir=None, *, label=None, device="cpu", lam=1.0,
                    target_tets=6500, voxel_size=None, force=False, mesh=None, h=None,
                    progress=None, solver_options=None, mesh_options=None, preview=True):
    """Flatten one subject: segmentation (+ image) NIfTI in, DESIGN.md outputs in ``out_dir``.

    Parameters
    ----------
    seg : path of the segmentation NIfTI (labelmap, 3D).
    image : optional path of the image on the same grid (3D or 4D); without it the
        (cleaned) placenta mask itself is resampled as ``flat_image``.
    out_dir : output folder; must be absent or empty unless ``force``.
    label : placenta label value in ``seg`` (default: any non-zero voxel).
    device : ``"cpu"`` or ``"cuda"[:n]`` for the solver and the resampling.
    lam : weight of the distortion term.
    target_tets : about how many tets fTetWild should make (paper: ~6,500).
    voxel_size : template grid spacing (mm); default the smallest input voxel size.
    force : replace a non-empty ``out_dir``.
    mesh : a precomputed mesh in world mm (path of a ``mesh.npz`` written by an earlier
        run, a ``.vtu``, a ``(verts, tets)`` pair or a dict): skips surface and meshing.
    h : template half height (mm); default the 95th percentile of the mask's distance
        transform.
    progress : ``progress(stage, seconds, message)`` called after each stage.
    solver_options : extra keyword arguments for :func:`torch_flatten.flatten_mesh`
        (``max_iter``, ``tol``, ``method``, ...).
    mesh_options : extra keyword arguments for :func:`torch_flatten.imaging.tetrahedralize`
        (``num_threads`` for process pools, ``epsilon``, ``max_tries``).
    preview : write ``preview.png``.

    Returns
    -------
    dict with ``out_dir``, ``files``, ``metrics`` (as written to metrics.json),
    ``seconds`` (per stage), ``warnings``.

    Raises
    ------
    InputError : a problem with an input file (names the file), including a non-empty
        output folder (``OutputDirError``, also a ``ValueError``).
    MeshError / RuntimeError : meshing or solving failed.
    """
    from .flatten import flatten_mesh

    if out_dir is None:
        raise ValueError("out_dir is required")
    t_start = time.perf_counter()
    seconds = {}
    notes = []

    def report(stage, t0, msg=""):
        seconds[stage] = time.perf_counter() - t0
        if progress is not None:
            progress(stage, seconds[stage], msg)

    device = _check_device(device)
    check_output_dir(out_dir, force)             # fail fast, before any work
    # ---- load --------------------------------------------------------------------
    t0 = time.perf_counter()
    segv = imaging.load_segmentation(seg)
    imgv = imaging.load_image(image, segv) if image is not None else None
    zooms = segv.zooms
    vox_min = float(zooms.min())
    report("load", t0, f"{segv.shape3} voxels of {np.round(zooms, 3).tolist()} mm"
           + (f", image with {imgv.n_frames} frame(s)" if imgv is not None else ", no image"))
    # ---- mask --------------------------------------------------------------------
    t0 = time.perf_counter()
    raw = imaging.select_label(segv, label)
    prep = imaging.preprocess_mask(raw, zooms, segv.path)
    for w in prep.warnings:
        notes.append(w)
        warnings.warn(f"{segv.path}: {w}", stacklevel=2)
    h_source = "given" if h is not None else "edt_p95"
    h_mm = float(h) if h is not None else imaging.half_height_from_mask(prep.mask, zooms)
    report("mask", t0, f"{int(prep.mask.sum())} voxels, {prep.n_components} piece(s), "
                       f"h = {h_mm:.2f} mm")
    # ---- surface + tets ----------------------------------------------------------
    mesh_info = {}
    if mesh is None:
        t0 = time.perf_counter()
        sv, sf = imaging.extract_surface(prep.field, segv.affine)
        sv, sf = imaging.clean_surface(sv, sf, segv.path)
        report("surface", t0, f"{len(sv)} vertices, {len(sf)} triangles")
        t0 = time.perf_counter()
        verts, tets, tinfo = imaging.tetrahedralize(sv, sf, target_tets, path=segv.path,
                                                    **dict(mesh_options or {}))
        mesh_info = {"source": "fTetWild", "surface_vertices": int(len(sv)),
                     "surface_faces": int(len(sf)), **tinfo, "target_tets": int(target_tets)}
        report("tets", t0, f"{len(tets)} tets, {len(verts)} vertices (edge "
                           f"{tinfo['edge_length_mm']:.2f} mm)")
    else:
        t0 = time.perf_counter()
        lo, hi = _mask_world_box(prep.mask, segv.affine)
        verts, tets, src = _mesh_input(mesh, lo - 2 * vox_min, hi + 2 * vox_min, segv.path)
        mesh_info = {"source": src}
        seconds["surface"] = 0.0
        report("tets", t0, f"given mesh: {len(tets)} tets, {len(verts)} vertices")
    # ---- labels + solve ------------------------------------------------------------
    t0 = time.perf_counter()
    opts = dict(solver_options or {})
    res = flatten_mesh(verts, tets, labels=None, h=h_mm, lam=lam, voxel_size=vox_min,
                       device=device, **opts)
    t_flat = time.perf_counter() - t0
    s_solver = dict(res.metrics.get("seconds", {}))
    seconds["labels"] = float(s_solver.get("labels", 0.0))
    seconds["solve"] = max(t_flat - seconds["labels"], 0.0)
    if progress is not None:
        counts = np.bincount(np.asarray(res.labels), minlength=4)
        progress("labels", seconds["labels"], f"{counts[1]} fetal, {counts[2]} maternal, "
                                              f"{counts[3]} rim vertices")
        progress("solve", seconds["solve"], f"{res.iterations} iterations, "
                 f"{'converged' if res.converged else 'NOT converged'} "
                 f"({res.metrics.get('stop_reason', '')}), |grad| {res.grad_norm:.2g}")
    # ---- resample ------------------------------------------------------------------
    t0 = time.perf_counter()
    spacing = float(voxel_size) if voxel_size is not None else vox_min
    fmap = FlatMap.from_result(res, segv.shape3, segv.affine, spacing=spacing, device=device)
    flat_mask = fmap.flat_mask()
    source = imgv.data if imgv is not None else prep.mask.astype(np.float32)
    flat_image = fmap.to_template(source, order=1)
    flat_labels = fmap.flat_labels()
    coords, cinfo = fmap.coords(prep.mask)
    report("resample", t0, f"template {fmap.template_shape} at {spacing:g} mm, "
                           f"{int(flat_mask.sum())} voxels inside; "
                           f"{cinfo['extrapolated_voxels']} of {cinfo['voxels']} input voxels "
                           "extrapolated")
    # ---- write ---------------------------------------------------------------------
    t0 = time.perf_counter()
    metrics = dict(res.metrics)
    metrics["solver_seconds"] = s_solver
    metrics.update({
        "inputs": {"segmentation": os.path.abspath(segv.path),
                   "image": os.path.abspath(imgv.path) if imgv is not None else None,
                   "label": label, "shape": list(segv.shape3),
                   "voxel_size_mm": zooms.tolist(), "affine": segv.affine.tolist(),
                   "frames": imgv.n_frames if imgv is not None else 0},
        "mask": {"voxels": int(prep.mask.sum()), "raw_voxels": int(raw.sum()),
                 "components": prep.n_components, "dropped_voxels": prep.dropped_voxels},
        "mesh": mesh_info, "h_source": h_source, "device": device,
        "template": {"shape": list(fmap.template_shape), "spacing_mm": spacing,
                     "affine": fmap.template_affine.tolist(),
                     "voxels_inside": int(flat_mask.sum())},
        "coords": cinfo, "warnings": notes,
    })
    tr = None
    if imgv is not None and imgv.data.ndim == 4:
        z = imgv.header.get_zooms()
        tr = float(z[3]) if len(z) > 3 else None
    with staged_output_dir(out_dir, force) as stage:
        p = lambda name: os.path.join(stage, name)  # noqa: E731
        write_nifti(p("flat_image.nii.gz"), flat_image, fmap.template_affine, tr=tr)
        write_nifti(p("flat_mask.nii.gz"), flat_mask, fmap.template_affine, dtype=np.uint8)
        write_nifti(p("flat_labels.nii.gz"), flat_labels, fmap.template_affine, dtype=np.uint8)
        write_nifti(p("coords.nii.gz"), coords, segv.affine, segv.header, intent="vector")
        point = {"labels": np.asarray(res.labels, np.int32)}
        cell = {"distortion": np.asarray(res.per_tet_distortion, np.float64),
                "log2_detJ": np.asarray(res.log2_detJ, np.float64)}
        write_vtu(p("mesh_original.vtu"), res.rest_verts, res.tets,
                  {**point, "flat_coords": res.verts}, cell)
        write_vtu(p("mesh_flat.vtu"), res.verts, res.tets,
                  {**point, "original_coords": res.rest_verts}, cell)
        imaging.save_mesh(p("mesh.npz"), res.rest_verts, res.tets)
        if preview:
            title = (f"{os.path.basename(segv.path)}: {metrics['n_tets']} tets, "
                     f"{metrics['iterations']} it, distortion above min "
                     f"{metrics['distortion_above_min']:.3f}, template distance p95 "
                     f"{metrics['template_distance_vox']['p95']:.2f} vox")
            write_preview(p("preview.png"), flat_image, flat_mask, flat_labels,
                          fmap.template_affine, res.h, res.per_tet_distortion,
                          res.log2_detJ, title=title)
        seconds["write"] = time.perf_counter() - t0
        seconds["mesh"] = seconds["mask"] + seconds.get("surface", 0.0) + seconds["tets"]
        seconds["total"] = time.perf_counter() - t_start
        metrics["seconds"] = {k: float(seconds.get(k, 0.0)) for k in
                              STAGES + ("mesh", "total")}
        write_json(p("metrics.json"), metrics)
        files = sorted(os.listdir(stage))
    if progress is not None:
        progress("write", seconds["write"], f"{len(files)} files in {out_dir}")
    return {"out_dir": os.path.abspath(out_dir), "files": files, "metrics": metrics,
            "seconds": metrics["seconds"], "warnings": notes, "result": res, "map": fmap}
