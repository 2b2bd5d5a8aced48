"""Atomic writers for a subject's outputs: NIfTI, .vtu (meshio), metrics.json, preview.png.

Every file is written to a temporary name in the same folder, then moved into place with
``os.replace`` (atomic on POSIX), so a reader never sees half a file.  The pipeline also
writes the whole subject into a temporary sibling folder and renames it into place at the
end (:func:`staged_output_dir`), so a failed run leaves nothing behind.

A write that fails (disk full, file too large, no permission, ...) raises
:class:`OutputWriteError` (an ``OSError``) naming the file and the cause.  A staging
folder carries an owner file (host, pid, process start time); a later run for the same
output folder removes the ones whose owner process is gone (a killed run).

The output folder is checked before any work (:func:`check_output_dir`): an existing
non-empty folder is replaced only with ``force`` and only when it holds a previous
torch_flatten result (its ``metrics.json`` carries the :data:`RESULT_KEY` marker and it
holds nothing but :data:`OUTPUT_FILES`), never when it is, or holds, an input or the
current working directory.
"""
from __future__ import annotations

import contextlib
from dataclasses import dataclass
import errno as _errno
import json
import math
import os
import shutil
import socket
import tempfile

import numpy as np

from .errors import InputError, OutputDirError  # noqa: F401 (re-exported)
from .mesh_io import write_vtu  # noqa: F401 (re-exported)

__all__ = ["atomic_path", "write_nifti", "write_json", "write_vtu", "write_preview",
           "staged_output_dir", "check_output_dir", "remove_stale_stages", "result_marker",
           "OutputDirError", "OutputWriteError", "OUTPUT_FILES", "RESULT_KEY",
           "OutputKind", "SUBJECT"]

#: The files of one subject's result folder (``preview.png`` is optional).
OUTPUT_FILES = ("flat_image.nii.gz", "flat_mask.nii.gz", "flat_labels.nii.gz",
                "coords.nii.gz", "mesh_original.vtu", "mesh_flat.vtu", "mesh.npz",
                "metrics.json", "preview.png", "sides.png")
#: The metrics.json key that marks a folder as a torch_flatten result.
RESULT_KEY = "torch_flatten"


@dataclass(frozen=True)
class OutputKind:
    """What a folder the tool writes holds, so that ``force`` replaces only its own kind.

    Attributes
    ----------
    name : how messages call a previous one (``"result"``).
    files : every file name such a folder may hold.
    marker_file : the JSON file whose :data:`RESULT_KEY` record marks it.
    marker_kind : that record's ``kind``.
    """

    name: str
    files: tuple
    marker_file: str
    marker_kind: str


#: One subject's result folder.
SUBJECT = OutputKind("result", OUTPUT_FILES, "metrics.json", "subject")
#: The owner file inside a staging folder.
OWNER_FILE = ".torch_flatten-owner"
_SHOW_FOREIGN = 5


class OutputWriteError(OSError):
    """Writing an output file failed; ``path`` names it, ``cause`` is the ``OSError``.

    ``str(err)`` is ``"<path>: could not write: <reason> (<ERRNO>)[; <detail>]"``.
    """

    def __init__(self, path, cause: OSError, detail: str = ""):
        super().__init__(cause.errno, cause.strerror or str(cause))
        self.path = str(path)
        self.cause = cause
        self.detail = detail

    def __str__(self):
        code = _errno.errorcode.get(self.cause.errno or 0)
        reason = self.cause.strerror or str(self.cause) or type(self.cause).__name__
        msg = f"{self.path}: could not write: {reason}" + (f" ({code})" if code else "")
        return msg + (f"; {self.detail}" if self.detail else "")


def result_marker(kind="subject") -> dict:
    """The ``metrics.json[RESULT_KEY]`` record that marks a torch_flatten result folder."""
    from . import __version__

    return {"version": __version__, "kind": kind}


@contextlib.contextmanager
def atomic_path(path):
    """Yield a temporary path beside ``path`` (same suffixes); move it into place on
    success, remove it on failure."""
    path = os.fspath(path)
    folder, name = os.path.split(os.path.abspath(path))
    # Keep the full suffix (.nii.gz, .vtu, ...): writers pick the format from it.
    try:
        fd, tmp = tempfile.mkstemp(prefix=".tmp-", suffix=f"-{name}", dir=folder)
    except OSError as exc:
        raise OutputWriteError(path, exc) from exc
    os.close(fd)
    try:
        yield tmp
        os.chmod(tmp, 0o666 & ~_umask())
        os.replace(tmp, path)
    except BaseException as exc:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        if isinstance(exc, OSError) and not isinstance(exc, OutputWriteError):
            raise OutputWriteError(path, exc) from exc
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


PREVIEW_DPI = 80


def write_preview(path, flat_image, flat_mask, flat_labels, template_affine, h,
                  distortion=None, log2_detj=None, title="", mask_only=False):
    """One-page PNG: en-face views (template x-y planes) of the flattened image near the
    fetal side, at mid-height and near the maternal side; a cross-section of the labels;
    histograms of the per-tet distortion and log2 det J.

    ``mask_only``: ``flat_image`` is the resampled mask itself (no image was given); the
    en-face views then show the placenta mid-grey with a black outline on white.
    """
    import matplotlib.pyplot as plt

    fig, _ = _preview_figure(flat_image, flat_mask, flat_labels, template_affine, h,
                             distortion, log2_detj, title, mask_only)
    try:
        with atomic_path(path) as tmp:
            fig.savefig(tmp, dpi=PREVIEW_DPI, format="png")
    finally:
        plt.close(fig)


def _preview_figure(flat_image, flat_mask, flat_labels, template_affine, h, distortion=None,
                    log2_detj=None, title="", mask_only=False):
    """The preview's figure and its (2, 3) axes (see :func:`write_preview`)."""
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
    # En-face views show template x across and y up (superior up in the default frame).
    extent_xy = [aff[0, 3] - s / 2, aff[0, 3] + s * (img.shape[0] - 0.5),
                 aff[1, 3] - s / 2, aff[1, 3] + s * (img.shape[1] - 0.5)]
    fig, axes = plt.subplots(2, 3, figsize=(14, 8.5))
    for ax, (name, z) in zip(axes[0], [("near fetal side", 0.6 * h), ("mid-height", 0.0),
                                       ("near maternal side", -0.6 * h)]):
        k = zslice(z)
        if mask_only:
            # The resampled mask is ~1 everywhere inside: a grey scale would draw it white
            # on the white background.
            m = mask[:, :, k].T
            ax.imshow(np.where(m, 0.5, np.nan), origin="lower", cmap="gray", vmin=0.0,
                      vmax=1.0, extent=extent_xy, interpolation="nearest")
            if m.any() and not m.all():
                ax.contour(m.astype(np.float32), levels=[0.5], colors="k", linewidths=0.8,
                           origin="lower", extent=extent_xy)
        else:
            sl = np.where(mask[:, :, k], img[:, :, k], np.nan).T
            im = ax.imshow(sl, origin="lower", cmap="gray", vmin=vmin, vmax=vmax,
                           extent=extent_xy, interpolation="nearest")
        ax.set_title(f"{name}: z = {z0 + k * s:+.1f} mm", fontsize=10)
        ax.set_xlabel("template x (mm)")
        ax.set_ylabel("template y (mm)")
        ax.set_aspect("equal")
    if not mask_only:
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
    return fig, axes


def check_output_dir(out_dir, force=False, inputs=None, kind=SUBJECT):
    """Check, before any work, that ``out_dir`` can receive a result.

    Parameters
    ----------
    out_dir : the output folder (need not exist).
    force : allow replacing an existing non-empty folder, which must then hold a previous
        output of the same ``kind``: its ``kind.marker_file`` carries a :data:`RESULT_KEY`
        record of ``kind.marker_kind`` and it holds nothing but ``kind.files``.
    inputs : ``{what: path}`` of the input files (``None`` values skipped): a folder that
        is, holds or lies above one of them is never replaced, nor one that is or holds
        the current working directory.
    kind : :data:`SUBJECT` (a subject's result) or another :class:`OutputKind`.

    Raises
    ------
    OutputDirError : naming ``out_dir`` as given and what is in the way.
    """
    given = os.fspath(out_dir)
    out = os.path.abspath(given)
    if os.path.lexists(out) and not os.path.isdir(out):
        raise OutputDirError(given, "output path exists and is not a folder")
    if not os.path.isdir(out):
        _check_creatable(given, out)
        return
    _check_not_protected(given, out, inputs)
    entries = sorted(os.listdir(out))
    if entries:
        if not force:
            raise OutputDirError(given, f"output folder is not empty (use --force / force=True "
                                        f"to replace a previous torch_flatten {kind.name})")
        foreign = [e for e in entries if e not in kind.files]
        if foreign:
            shown = ", ".join(foreign[:_SHOW_FOREIGN])
            more = (f" and {len(foreign) - _SHOW_FOREIGN} more"
                    if len(foreign) > _SHOW_FOREIGN else "")
            raise OutputDirError(given, f"refusing to replace the output folder: it holds "
                                        f"files that are not torch_flatten outputs ({shown}"
                                        f"{more}); --force only replaces a previous "
                                        f"{kind.name}")
        if not _is_result(out, kind):
            raise OutputDirError(given, f"refusing to replace the output folder: its "
                                        f"{kind.marker_file} does not mark it as a "
                                        f"torch_flatten {kind.name}; --force only replaces "
                                        f"a previous {kind.name}")
    parent = os.path.dirname(out)
    if not os.access(parent, os.W_OK | os.X_OK):
        raise OutputDirError(given, f"cannot write the output folder: its parent folder "
                                    f"{parent} is not writable")


def _check_creatable(given, out):
    """The nearest existing ancestor of a missing ``out`` must be a writable folder."""
    anc = os.path.dirname(out)
    while not os.path.lexists(anc) and os.path.dirname(anc) != anc:
        anc = os.path.dirname(anc)
    if not os.path.isdir(anc):
        raise OutputDirError(given, f"cannot create the output folder: {anc} is not a folder")
    if not os.access(anc, os.W_OK | os.X_OK):
        raise OutputDirError(given, f"cannot create the output folder: {anc} is not writable")


def _within(path, folder):
    """Is ``path`` ``folder`` itself or inside it (real paths)?"""
    try:
        return os.path.commonpath([path, folder]) == folder
    except ValueError:      # different drives
        return False


def _check_not_protected(given, out, inputs):
    real = os.path.realpath(out)
    cwd = os.path.realpath(os.getcwd())
    if _within(cwd, real):
        what = "is" if cwd == real else "holds"
        raise OutputDirError(given, f"refusing to use the output folder: it {what} the current "
                                    f"working directory {cwd}; choose another folder")
    for kind, path in (inputs or {}).items():
        if path is None:
            continue
        p = os.path.realpath(os.fspath(path))
        if _within(p, real):
            what = "is" if p == real else "holds"
            raise OutputDirError(given, f"refusing to replace the output folder: it {what} "
                                        f"the input {kind} {os.fspath(path)}")


def _is_result(folder, kind=SUBJECT):
    try:
        with open(os.path.join(folder, kind.marker_file)) as fh:
            m = json.load(fh)
    except (OSError, ValueError):
        return False
    if not isinstance(m, dict):
        return False
    rec = m.get(RESULT_KEY)
    # Cohort results written before the marker existed carry the runner's own record.
    return ((isinstance(rec, dict) and rec.get("kind") == kind.marker_kind)
            or (kind is SUBJECT and isinstance(m.get("cohort"), dict)))


# ---- staging folders and their owners -------------------------------------------------
def _proc_start(pid):
    """The start time of process ``pid`` (clock ticks since boot; Linux), else None.
    Tells a live owner from a later process that reuses its pid."""
    try:
        with open(f"/proc/{int(pid)}/stat") as fh:
            stat = fh.read()
        return int(stat[stat.rindex(")") + 2:].split()[19])
    except (OSError, ValueError, IndexError):
        return None


def _write_owner(folder):
    pid = os.getpid()
    with open(os.path.join(folder, OWNER_FILE), "w") as fh:
        json.dump({"host": socket.gethostname(), "pid": pid, "start": _proc_start(pid)}, fh)


def _owner_gone(folder):
    """True only when ``folder``'s owner file names a process of this host that has
    ended; False when it is alive, on another host, or the folder has no owner file."""
    try:
        with open(os.path.join(folder, OWNER_FILE)) as fh:
            info = json.load(fh)
        host, pid, start = info["host"], int(info["pid"]), info.get("start")
    except (OSError, ValueError, KeyError, TypeError):
        return False
    if host != socket.gethostname() or pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    except PermissionError:     # alive, another user's
        pass
    now = _proc_start(pid)
    return start is not None and now is not None and now != start


def _stage_prefixes(out):
    base = os.path.basename(out)
    return f".{base}.partial-", f".{base}.old-"


def remove_stale_stages(out_dir):
    """Remove the staging folders of ``out_dir`` that a killed run left behind.

    Only folders named like ours whose owner file names a process of this host that has
    ended; a live run's folders and folders without an owner file are kept.  A previous
    result that such a run had moved aside (``.NAME.old-*``) is moved back when
    ``out_dir`` is missing.  Returns the paths removed or restored.
    """
    out = os.path.abspath(os.fspath(out_dir))
    parent = os.path.dirname(out)
    partial, old = _stage_prefixes(out)
    try:
        names = sorted(os.listdir(parent))
    except OSError:
        return []
    done = []
    for name in names:
        path = os.path.join(parent, name)
        if not name.startswith((partial, old)) or os.path.islink(path) \
                or not os.path.isdir(path) or not _owner_gone(path):
            continue
        if name.startswith(old) and not os.path.lexists(out):
            with contextlib.suppress(OSError):
                os.unlink(os.path.join(path, OWNER_FILE))
                os.replace(path, out)
                done.append(path)
            continue
        shutil.rmtree(path, ignore_errors=True)
        if not os.path.lexists(path):
            done.append(path)
    return done


@contextlib.contextmanager
def staged_output_dir(out_dir, force=False, inputs=None, kind=SUBJECT):
    """Yield a temporary sibling folder to write into; on success it replaces ``out_dir``.

    ``out_dir`` is checked as :func:`check_output_dir` (``force``, ``inputs``, ``kind``) before and
    again at the end.  On failure the staging folder is removed and ``out_dir`` is left as
    it was; a failed write raises :class:`OutputWriteError` naming the file as it would
    have been in ``out_dir``.  Stale staging folders of ``out_dir`` (their owner process
    has ended) are removed first.
    """
    given = os.fspath(out_dir)
    out_dir = os.path.abspath(given)
    remove_stale_stages(out_dir)
    check_output_dir(given, force, inputs, kind)
    parent = os.path.dirname(out_dir)
    partial, old_prefix = _stage_prefixes(out_dir)
    try:
        os.makedirs(parent, exist_ok=True)
    except OSError as exc:
        raise OutputDirError(given, f"cannot create its parent folder {parent}: "
                                    f"{exc.strerror or exc}") from exc
    existed = os.path.lexists(out_dir)
    stage = None
    try:
        stage = tempfile.mkdtemp(prefix=partial, dir=parent)
        _write_owner(stage)
        yield stage
        check_output_dir(given, force, inputs, kind)
        os.unlink(os.path.join(stage, OWNER_FILE))
        old = None
        if os.path.exists(out_dir):
            old = tempfile.mkdtemp(prefix=old_prefix, dir=parent)
            os.rmdir(old)
            os.replace(out_dir, old)
            with contextlib.suppress(OSError):
                _write_owner(old)
        try:
            os.replace(stage, out_dir)
        except BaseException:
            if old is not None:
                with contextlib.suppress(OSError):
                    os.unlink(os.path.join(old, OWNER_FILE))
                os.replace(old, out_dir)
            raise
        stage = None
        with contextlib.suppress(OSError):
            os.chmod(out_dir, 0o777 & ~_umask())
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
    except OSError as exc:
        if stage is not None:
            shutil.rmtree(stage, ignore_errors=True)
        path = getattr(exc, "path", None) or exc.filename or out_dir
        if stage is not None and _within(os.path.abspath(os.fspath(path)), stage):
            path = os.path.join(out_dir, os.path.relpath(path, stage))
        cause = exc.cause if isinstance(exc, OutputWriteError) else exc
        raise OutputWriteError(path, cause, f"{given} was left as it was" if existed
                               else "nothing was written") from exc
    except BaseException:
        if stage is not None:
            shutil.rmtree(stage, ignore_errors=True)
        raise


def _umask():
    m = os.umask(0)
    os.umask(m)
    return m
