"""Atomic writers for a subject's outputs: NIfTI, .vtu (pyvista), metrics.json, preview.png.

Every file is written to a temporary name in the same folder, then moved into place with
``os.replace`` (atomic on POSIX), so a reader never sees half a file.  The pipeline also
writes the whole subject into a temporary sibling folder and renames it into place at the
end (:func:`staged_output_dir`), so a failed run leaves nothing behind.
"""
from __future__ import annotations

import contextlib
import json
import math
import os
import shutil
import tempfile

import numpy as np

from .errors import InputError, OutputDirError  # noqa: F401 (re-exported)

__all__ = ["atomic_path", "write_nifti", "write_json", "write_vtu", "write_preview",
           "staged_output_dir", "check_output_dir", "OutputDirError"]



@contextlib.contextmanager
def atomic_path(path):
    """Yield a temporary path beside ``path`` (same suffixes); move it into place on
    success, remove it on failure."""
    path = os.fspath(path)
    folder, name = os.path.split(os.path.abspath(path))
    # Keep the full suffix (.nii.gz, .vtu, ...): writers pick the format from it.
    fd, tmp = tempfile.mkstemp(prefix=".tmp-", suffix=f"-{name}", dir=folder)
    os.close(fd)
    try:
        yield tmp
        os.chmod(tmp, 0o666 & ~_umask())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise


def write_nifti(path, data, affine, header=None, dtype=np.float32, tr=None, intent=None):
    """Write ``data`` as NIfTI-1 with ``affine`` (sform and qform set, mm units).

    With ``header`` (the input's), its fields (description, ...) are kept and the data
    type and shape are set from ``data``.  ``tr``: the 4th zoom (seconds) of a 4D image;
    ``intent``: a NIfTI intent name (e.g. ``"vector"`` for coordinate maps).
    """
    import nibabel as nib

    data = np.asarray(data, dtype=dtype)
    hdr = header.copy() if header is not None else None
    if hdr is not None and not isinstance(hdr, nib.Nifti1Header):
        hdr = nib.Nifti1Header.from_header(hdr)
    img = nib.Nifti1Image(data, np.asarray(affine, np.float64), header=hdr)
    img.set_data_dtype(dtype)
    img.header.set_xyzt_units("mm", "sec")
    # Keep the input's sform/qform codes (scanner, aligned, ...) when its header is given.
    scode = int(hdr["sform_code"]) if hdr is not None and int(hdr["sform_code"]) > 0 else 1
    qcode = int(hdr["qform_code"]) if hdr is not None and int(hdr["qform_code"]) > 0 else 1
    img.set_sform(np.asarray(affine, np.float64), code=scode)
    img.set_qform(np.asarray(affine, np.float64), code=qcode)
    # Never inherit a rescale slope/intercept from the input header.
    img.header.set_slope_inter(1.0, 0.0)
    if data.ndim == 4:
        z = list(img.header.get_zooms()[:3]) + [float(tr) if tr else 1.0]
        img.header.set_zooms(z)
    if intent is not None:
        img.header.set_intent(intent)
    with atomic_path(path) as tmp:
        nib.save(img, tmp)


def write_json(path, obj):
    """Write ``obj`` as indented JSON (NaN/inf become null)."""
    def clean(o):
        if isinstance(o, dict):
            return {str(k): clean(v) for k, v in o.items()}
        if isinstance(o, (list, tuple)):
            return [clean(v) for v in o]
        if isinstance(o, np.ndarray):
            return clean(o.tolist())
        if isinstance(o, (np.integer,)):
            return int(o)
        if isinstance(o, (float, np.floating)):
            return float(o) if math.isfinite(o) else None
        if isinstance(o, (bool, np.bool_)):
            return bool(o)
        if hasattr(o, "item") and callable(o.item):  # torch scalars
            return clean(o.item())
        return o

    with atomic_path(path) as tmp:
        with open(tmp, "w") as fh:
            json.dump(clean(obj), fh, indent=2, sort_keys=False)
            fh.write("\n")


def write_vtu(path, verts, tets, point_data=None, cell_data=None):
    """Write a tet mesh as a VTK UnstructuredGrid (``.vtu``) with point and cell data."""
    import pyvista as pv

    verts = np.asarray(verts, np.float64)
    tets = np.asarray(tets, np.int64)
    cells = np.hstack([np.full((len(tets), 1), 4, np.int64), tets]).ravel()
    types = np.full(len(tets), pv.CellType.TETRA, np.uint8)
    grid = pv.UnstructuredGrid(cells, types, verts)
    for k, v in (point_data or {}).items():
        grid.point_data[k] = np.asarray(v)
    for k, v in (cell_data or {}).items():
        grid.cell_data[k] = np.asarray(v)
    with atomic_path(path) as tmp:
        grid.save(tmp)


def write_preview(path, flat_image, flat_mask, flat_labels, template_affine, h,
                  distortion=None, log2_detj=None, title=""):
    """One-page PNG: en-face views (template x-y planes) of the flattened image near the
    fetal side, at mid-height and near the maternal side; a cross-section of the labels;
    histograms of the per-tet distortion and log2 det J."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt
    from matplotlib.colors import ListedColormap

    img = np.asarray(flat_image, np.float32)
    if img.ndim == 4:
        img = img[..., 0]
    mask = np.asarray(flat_mask) > 0
    lab = np.asarray(flat_labels)
    aff = np.asarray(template_affine, np.float64)
    s = float(aff[0, 0])
    z0 = float(aff[2, 3])
    nz = img.shape[2]

    def zslice(z_mm):
        return int(np.clip(round((z_mm - z0) / s), 0, nz - 1))

    vals = img[mask]
    vmin, vmax = (np.percentile(vals, [1, 99]) if vals.size else (0.0, 1.0))
    if vmax <= vmin:
        vmax = vmin + 1.0
    extent_xy = [aff[1, 3] - s / 2, aff[1, 3] + s * (img.shape[1] - 0.5),
                 aff[0, 3] - s / 2, aff[0, 3] + s * (img.shape[0] - 0.5)]
    fig, axes = plt.subplots(2, 3, figsize=(14, 8.5))
    for ax, (name, z) in zip(axes[0], [("near fetal side", 0.6 * h), ("mid-height", 0.0),
                                       ("near maternal side", -0.6 * h)]):
        k = zslice(z)
        sl = np.where(mask[:, :, k], img[:, :, k], np.nan)
        im = ax.imshow(sl, origin="lower", cmap="gray", vmin=vmin, vmax=vmax, extent=extent_xy,
                       interpolation="nearest")
        ax.set_title(f"{name}: z = {z0 + k * s:+.1f} mm", fontsize=10)
        ax.set_xlabel("template y (mm)")
        ax.set_ylabel("template x (mm)")
        ax.set_aspect("equal")
    fig.colorbar(im, ax=axes[0, 2], fraction=0.046, pad=0.04, label="intensity")
    # Labels: cross-section through the template centre (x-z plane), and en-face at mid-height.
    cmap = ListedColormap(["#ffffff", "#d62728", "#1f77b4", "#2ca02c", "#dddddd"])
    j = lab.shape[1] // 2
    ext_xz = [aff[0, 3] - s / 2, aff[0, 3] + s * (lab.shape[0] - 0.5),
              z0 - s / 2, z0 + s * (lab.shape[2] - 0.5)]
    axes[1, 0].imshow(lab[:, j, :].T, origin="lower", cmap=cmap, vmin=-0.5, vmax=4.5,
                      extent=ext_xz, interpolation="nearest")
    axes[1, 0].set_aspect("auto")
    axes[1, 0].set_title("labels, x-z section, z stretched\n(red fetal, blue maternal, green rim, grey inside)",
                         fontsize=10)
    axes[1, 0].set_xlabel("template x (mm)")
    axes[1, 0].set_ylabel("template z (mm)")
    if distortion is not None:
        d = np.asarray(distortion, np.float64) / 6.0
        axes[1, 1].hist(d[np.isfinite(d)], bins=50, color="#555555")
        axes[1, 1].set_yscale("log")
        axes[1, 1].set_title("per-tet distortion D_k / 6 (1 = isometric)", fontsize=10)
        axes[1, 1].set_xlabel("D_k / 6")
    if log2_detj is not None:
        l2 = np.asarray(log2_detj, np.float64)
        axes[1, 2].hist(l2[np.isfinite(l2)], bins=50, color="#555555")
        axes[1, 2].set_yscale("log")
        axes[1, 2].set_title("per-tet log2 det J (0 = volume kept)", fontsize=10)
        axes[1, 2].set_xlabel("log2 det J")
    if title:
        fig.suptitle(title)
    fig.subplots_adjust(wspace=0.35, hspace=0.35)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=80, format="png")
    plt.close(fig)


def check_output_dir(out_dir, force=False):
    """Refuse a non-empty output folder unless ``force``; refuse a path that is a file."""
    out_dir = os.fspath(out_dir)
    if os.path.exists(out_dir):
        if not os.path.isdir(out_dir):
            raise OutputDirError(out_dir, "output path exists and is not a folder")
        if os.listdir(out_dir) and not force:
            raise OutputDirError(out_dir, "output folder is not empty (use --force / "
                                          "force=True to replace its contents)")


@contextlib.contextmanager
def staged_output_dir(out_dir, force=False):
    """Yield a temporary sibling folder to write into; on success it replaces ``out_dir``
    (an old non-empty one only with ``force``), on failure it is removed."""
    out_dir = os.path.abspath(os.fspath(out_dir))
    check_output_dir(out_dir, force)
    parent = os.path.dirname(out_dir)
    os.makedirs(parent, exist_ok=True)
    stage = tempfile.mkdtemp(prefix=f".{os.path.basename(out_dir)}.partial-", dir=parent)
    try:
        yield stage
        check_output_dir(out_dir, force)
        old = None
        if os.path.exists(out_dir):
            old = tempfile.mkdtemp(prefix=f".{os.path.basename(out_dir)}.old-", dir=parent)
            os.rmdir(old)
            os.replace(out_dir, old)
        try:
            os.replace(stage, out_dir)
        except BaseException:
            if old is not None:
                os.replace(old, out_dir)
            raise
        os.chmod(out_dir, 0o777 & ~_umask())
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
    except BaseException:
        shutil.rmtree(stage, ignore_errors=True)
        raise


def _umask():
    m = os.umask(0)
    os.umask(m)
    return m
