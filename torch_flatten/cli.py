"""Command line: ``torch-flatten`` (also ``python -m torch_flatten``).

Flatten one subject::

    torch-flatten SEG [--image IMG] --out DIR [--label N | --threshold T]
                  [--device cpu|cuda] [--lam L] [--tets N] [--template-voxel MM]
                  [--mesher lattice|ftetwild] [--mesh PATH] [--h MM] [--max-iter N]
                  [--dtype float64|float32]
                  [--swap-sides] [--landmark X,Y,Z | --landmark-mask FILE]
                  [--force] [--no-preview] [--quiet]

Flatten a cohort (the options of ``scripts/flatten_cohort.py``)::

    torch-flatten cohort INPUT --out DIR [options]

Map a template-space volume (labels, a drawn landmark, a statistic map) back onto the
original grid of a flattened subject::

    torch-flatten unflatten RESULT_DIR VOLUME --out OUT.nii.gz [--order 0|1]

Average a flattened cohort in one common template frame (mean, std, count maps;
docs/atlas.md)::

    torch-flatten atlas COHORT_OUT --out ATLAS_DIR [--frame mm|radius] [--spacing MM]

The output files are described in docs/outputs.md, the flat map's in-plane frame (and
``--landmark``) in docs/frame.md.  A line goes to stderr when each stage
starts (``torch-flatten: tets ...``) and when it ends (with its seconds), a one-screen
summary at the end to stdout.

Exit status: 0 success; 3 written, but the result failed a plausibility check
(:mod:`torch_flatten.qc`: ``metrics.json`` ``status`` is ``suspect``, ``qc.reasons`` says
why; a warning names them); 2 bad input, a bad option value or an output folder that cannot
be used (``torch-flatten: error: <file or option>: <problem>``), checked before any work;
1 any other failure: meshing, the solver, or writing the outputs (``torch-flatten: error:
<file>: could not write: <reason> (<ERRNO>); ...``: disk full, file too large, ...; the
output folder is left as it was); 130 interrupted.
"""
from __future__ import annotations

import argparse
import math
import os
import sys
import warnings

__all__ = ["main", "build_parser", "build_unflatten_parser"]

PROG = "torch-flatten"
# Written, but the result failed a plausibility check (metrics.json: status, qc.reasons).
EXIT_SUSPECT = 3
# Python argument names (ArgumentError.name) -> the option a user typed.
_OPTION = {"device": "--device", "lam": "--lam", "target_tets": "--tets",
           "voxel_size": "--template-voxel", "h": "--h", "max_iter": "--max-iter",
           "label": "--label", "threshold": "--threshold", "out_dir": "--out",
           "swap_sides": "--swap-sides", "landmark": "--landmark", "dtype": "--dtype"}


def _err(msg):
    print(f"{PROG}: error: {msg}", file=sys.stderr)


def _number(text):
    try:
        return float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None


def _positive(text):
    v = _number(text)
    if not (math.isfinite(v) and v > 0):
        raise argparse.ArgumentTypeError(f"must be a finite number > 0 (got {text})")
    return v


def _point(text):
    parts = text.replace(" ", "").split(",")
    try:
        v = [float(x) for x in parts]
    except ValueError:
        v = []
    if len(v) != 3 or not all(math.isfinite(x) for x in v):
        raise argparse.ArgumentTypeError(f"must be three finite numbers X,Y,Z (world mm), "
                                         f"got {text!r}")
    return tuple(v)


def _int_at_least(low):
    def parse(text):
        try:
            v = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None
        if v < low:
            raise argparse.ArgumentTypeError(f"must be an integer >= {low} (got {text})")
        return v
    return parse


def build_parser():
    from . import __version__

    p = argparse.ArgumentParser(
        prog=PROG,
        description="Flatten a placenta segmentation (and its image) onto the two-plane "
                    "template. Outputs (see docs/outputs.md): flat_image/flat_mask/"
                    "flat_labels/coords .nii.gz, mesh_original/mesh_flat .vtu, mesh.npz, "
                    "metrics.json, preview.png. Other commands: 'torch-flatten cohort "
                    "INPUT --out DIR [options]' flattens a cohort (folder or CSV manifest; "
                    "see 'torch-flatten cohort -h'); 'torch-flatten unflatten RESULT_DIR "
                    "VOLUME --out OUT' maps a template-space volume back to the original "
                    "grid; 'torch-flatten atlas COHORT_OUT --out DIR' averages a flattened "
                    "cohort in one template frame (see 'torch-flatten atlas -h'). Exit status 0: written and plausible; 3: written but flagged suspect (see "
                    "metrics.json qc.reasons and sides.png); 2: bad input or option; 1: any "
                    "other failure.")
    p.add_argument("seg", metavar="SEG",
                   help="segmentation NIfTI (labelmap, or a probability map with --threshold)")
    p.add_argument("--image", metavar="IMG", help="image NIfTI on the same grid (3D or 4D)")
    p.add_argument("--out", metavar="DIR", required=True,
                   help="output folder: absent or empty (with --force: a previous "
                        "torch-flatten result)")
    p.add_argument("--label", type=int, default=None, metavar="N",
                   help="placenta label value in SEG (default: any non-zero voxel)")
    p.add_argument("--threshold", type=_positive, default=None, metavar="T",
                   help="SEG is a probability map: voxels >= T are placenta")
    p.add_argument("--device", default="cpu", help="cpu or cuda[:n] (default cpu)")
    p.add_argument("--lam", type=_positive, default=1.0, metavar="L",
                   help="distortion weight, > 0 (default 1)")
    p.add_argument("--tets", type=_int_at_least(100), default=6500, metavar="N",
                   help="target number of tets (default 6500)")
    # Two arguments on one dest (not one with two names) so that an error names the
    # spelling that was typed.
    p.add_argument("--template-voxel", dest="voxel_size", type=_positive, default=None,
                   metavar="MM",
                   help="spacing of the (isotropic) template grid of flat_image/flat_mask/"
                        "flat_labels, mm, finite > 0 (default: the smallest input voxel "
                        "size); finer than the input gives more slices through the "
                        "thickness")
    p.add_argument("--voxel-size", dest="voxel_size", type=_positive, default=None,
                   metavar="MM", help="the same as --template-voxel")
    p.add_argument("--mesher", default="lattice", choices=("lattice", "ftetwild"),
                   help="tet mesher: lattice (default; deterministic, seconds) or ftetwild "
                        "(not reproducible, minutes on fine anisotropic grids)")
    p.add_argument("--mesh", metavar="PATH",
                   help="use this mesh (mesh.npz of an earlier run, or .vtu) instead of "
                        "meshing: reproducible reruns")
    p.add_argument("--h", type=_positive, default=None, metavar="MM",
                   help="fix the template half height (mm); by default h is solved for "
                        "jointly with the map, and the 95th percentile of the mask's "
                        "distance transform only starts that fit")
    p.add_argument("--max-iter", type=_int_at_least(1), default=None, metavar="N",
                   help="solver iteration cap (default: the solver's)")
    p.add_argument("--dtype", default="float64", choices=("float64", "float32"),
                   help="solver precision (default float64); float32 converges to a "
                        "tolerance that means the same (docs/solver.md) and is recorded "
                        "as metrics.json dtype")
    p.add_argument("--swap-sides", action="store_true",
                   help="exchange the fetal and maternal sides of the automatic labelling "
                        "(for a placenta that came out upside down; pair it with --mesh "
                        "OLD_OUT/mesh.npz and a new --out to keep the same mesh)")
    where = p.add_mutually_exclusive_group()
    where.add_argument("--landmark", type=_point, default=None, metavar="X,Y,Z",
                       help="a point in world mm (the segmentation's space, e.g. the cord "
                            "insertion) within 20 mm of the placenta: the flat map is "
                            "turned so that it lies on the template +x axis (default: the "
                            "patient's superior direction along +y; see docs/frame.md)")
    where.add_argument("--landmark-mask", metavar="FILE", default=None,
                       help="a NIfTI mask (any grid) whose non-zero voxels' world centroid "
                            "is the landmark")
    p.add_argument("--force", action="store_true",
                   help="replace an output folder that holds a previous torch-flatten "
                        "result (and nothing else)")
    p.add_argument("--no-preview", action="store_true", help="do not write preview.png")
    p.add_argument("--quiet", action="store_true", help="no progress lines")
    p.add_argument("--version", action="version", version=f"{PROG} {__version__}")
    return p


def build_unflatten_parser():
    p = argparse.ArgumentParser(
        prog=f"{PROG} unflatten",
        description="Map a template-space NIfTI volume (e.g. flat_labels.nii.gz, a drawn "
                    "landmark, a statistic map) back onto the original grid of a result "
                    "folder, through its coords.nii.gz. Every voxel of the cleaned "
                    "segmentation mask (finite coords) reads the volume at its template "
                    "coordinates; the rest are 0. On the result's own template grid only "
                    "voxels inside flat_mask are read: a mask voxel whose coordinates fall "
                    "between the rim voxels and the zeros outside, or just beyond the "
                    "planes (mask voxels outside the tet mesh, mapped by extrapolation), "
                    "takes the nearest flat_mask voxel, so every mask voxel gets a value. "
                    "A volume on another grid is sampled plainly (a warning says so).",
        epilog="See docs/outputs.md. Exit status 0: written; 2: bad folder, volume or "
               "option; 1: any other failure.")
    p.add_argument("result", metavar="RESULT_DIR", help="output folder of torch-flatten")
    p.add_argument("volume", metavar="VOLUME", help="NIfTI volume in template space (3D or "
                                                    "4D)")
    p.add_argument("--out", required=True, metavar="OUT", help="output NIfTI (input grid)")
    p.add_argument("--order", type=int, choices=(0, 1), default=None,
                   help="0 nearest (labels, landmarks; default for integer volumes), "
                        "1 trilinear over flat_mask (default for float volumes)")
    p.add_argument("--force", action="store_true", help="overwrite OUT")
    return p


def _unflatten(argv):
    import numpy as np

    from .errors import ArgumentError
    from .nifti import InputError, load_nifti
    from .resample import map_to_original

    args = build_unflatten_parser().parse_args(argv)

    def show(message, category, filename, lineno, file=None, line=None):
        print(f"{PROG}: warning: {message}", file=sys.stderr, flush=True)

    with warnings.catch_warnings():
        warnings.simplefilter("always")
        warnings.showwarning = show
        try:
            for name in ("coords.nii.gz", "flat_mask.nii.gz"):
                path = os.path.join(args.result, name)
                if not os.path.isfile(path):
                    raise InputError(args.result, f"not a torch-flatten result folder (no {name})")
            vol = load_nifti(args.volume, "template volume")
            if os.path.exists(args.out) and not args.force:
                raise InputError(args.out, "output file exists (use --force)")
            order = args.order
            if order is None:
                order = 0 if np.issubdtype(vol.data.dtype, np.integer) else 1
            out = map_to_original(args.result, args.volume, order=order, out_path=args.out)
        except InputError as exc:
            _err(str(exc))
            return 2
        except ArgumentError as exc:
            _err(f"{args.volume}: {exc.problem}")
            return 2
        except Exception as exc:  # pragma: no cover - unexpected
            _err(f"{args.volume}: {type(exc).__name__}: {exc}")
            return 1
    nz = int(np.count_nonzero(np.nan_to_num(out)))
    print(f"wrote {args.out}: {out.shape}, {nz} non-zero voxels (order {order})")
    return 0


def _sides_line(sides):
    if sides.get("source") == "given":
        return "given" + (", swapped" if sides.get("swapped") else "")
    if "margin" not in sides:
        return "n/a"
    return (f"maternal/fetal hull-area share {sides['maternal_hull_share']:.2f}/"
            f"{sides['fetal_hull_share']:.2f}" + (" (AMBIGUOUS)" if sides["ambiguous"] else "")
            + (", swapped by --swap-sides" if sides.get("swapped") else ""))


def _frame_line(frame):
    if not frame:
        return "n/a"
    if frame["rule"] == "landmark":
        return (f"landmark on +x (turned {frame['angle_deg']:+.1f} deg, "
                f"{frame['landmark_distance_mm']:.1f} mm outside the mesh)")
    return (f"{frame['rule']} along +y (turned {frame['angle_deg']:+.1f} deg, in-plane "
            f"share {frame['axis_projection'][frame['rule']]:.2f})")


def _summary(out):
    m = out["metrics"]
    s = m["seconds"]
    td = m["template_distance_vox"]
    lines = [
        f"{PROG}: wrote {out['out_dir']}",
        f"  mesh        {m['n_verts']} vertices, {m['n_tets']} tets ({m['mesh'].get('source')})",
        f"  solver      {m['iterations']} iterations, "
        f"{'converged' if m['converged'] else 'NOT converged'} ({m.get('stop_reason', '')}), "
        f"|grad| {m['grad_norm']:.3g}, backend {m.get('backend')}, device {m.get('device')}, "
        f"{m.get('dtype', 'float64')}",
        f"  template    h = {m['h_mm']:.2f} mm ({m['h_source']}), grid {tuple(m['template']['shape'])} "
        f"at {m['template']['spacing_mm']:g} mm",
        f"  distance    template distance (voxels) median {td['median']:.2f}, p95 {td['p95']:.2f}, "
        f"max {td['max']:.2f}",
        f"  distortion  above min {m['distortion_above_min']:.4f}, log2 detJ mean "
        f"{m['log2_detJ']['mean']:+.3f} std {m['log2_detJ']['std']:.3f}, flipped {m['flipped_tets']}",
        f"  sides       {_sides_line(m.get('sides', {}))}",
        f"  frame       {_frame_line(m.get('frame') or {})}",
        f"  coords      {m['coords']['voxels']} voxels, {m['coords']['extrapolated_voxels']} "
        "outside the mesh (extrapolated)",
        f"  status      {m.get('status', 'ok').upper()}"
        + ("" if m.get("status", "ok") == "ok" else
           " (" + "; ".join(m.get("qc", {}).get("reasons", [])) + ")"),
        "  seconds     " + ", ".join(f"{k} {s[k]:.1f}" for k in
                                     ("load", "mask", "surface", "tets", "labels", "solve",
                                      "resample", "write", "total")),
    ]
    for w in m.get("warnings", []):
        lines.append(f"  warning     {w}")
    return "\n".join(lines)


def main(argv=None) -> int:
    """Run the command line; returns the exit status."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] == "unflatten":
        return _unflatten(argv[1:])
    if argv and argv[0] == "cohort":
        from .cmdline.cohort import main as cohort_main
        return cohort_main(argv[1:], prog=f"{PROG} cohort")
    if argv and argv[0] == "atlas":
        from .cmdline.atlas import main as atlas_main
        return atlas_main(argv[1:], prog=f"{PROG} atlas")
    args = build_parser().parse_args(argv)

    from .errors import ArgumentError, InputError, MeshError
    from .outputs import OutputWriteError

    def progress(stage, seconds, msg, event="end"):
        if args.quiet:
            return
        if event == "start":
            print(f"{PROG}: {stage} ..." + (f"  {msg}" if msg else ""), file=sys.stderr,
                  flush=True)
        else:
            print(f"{PROG}: {stage:<9s}{seconds:8.2f} s  {msg}", file=sys.stderr, flush=True)

    def show(message, category, filename, lineno, file=None, line=None):
        print(f"{PROG}: warning: {message}", file=sys.stderr, flush=True)

    import torch

    opts = {"dtype": getattr(torch, args.dtype)}
    if args.max_iter is not None:
        opts["max_iter"] = args.max_iter
    if args.swap_sides:
        opts["swap_sides"] = True
    with warnings.catch_warnings():
        warnings.simplefilter("always")
        warnings.showwarning = show
        try:
            from .pipeline import flatten_subject, landmark_from_mask

            landmark = args.landmark
            if args.landmark_mask is not None:
                landmark = landmark_from_mask(args.landmark_mask)
            out = flatten_subject(args.seg, args.image, args.out, label=args.label,
                                  threshold=args.threshold, device=args.device, lam=args.lam,
                                  target_tets=args.tets, voxel_size=args.voxel_size,
                                  force=args.force, mesh=args.mesh, h=args.h,
                                  progress=progress, solver_options=opts,
                                  preview=not args.no_preview, mesher=args.mesher,
                                  landmark=landmark)
        except InputError as exc:           # OutputDirError included
            _err(str(exc))
            return 2
        except ArgumentError as exc:
            if exc.name == "landmark" and args.landmark_mask is not None:
                _err(f"{args.landmark_mask}: the centroid of this landmark mask, "
                     f"{exc.problem}")
            else:
                _err(f"{_OPTION.get(exc.name, exc.name)}: {exc.problem}")
            return 2
        except OutputWriteError as exc:
            _err(str(exc))
            return 1
        except MeshError as exc:
            _err(f"{args.mesh or args.seg}: could not flatten the mesh: {exc}")
            return 1
        except KeyboardInterrupt:
            _err("interrupted; nothing written")
            return 130
        except Exception as exc:
            _err(f"{args.seg}: {type(exc).__name__}: {exc}")
            return 1
    print(_summary(out))
    return EXIT_SUSPECT if out["metrics"].get("status") == "suspect" else 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
