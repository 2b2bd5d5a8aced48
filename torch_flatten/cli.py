"""Command line: ``torch-flatten`` (also ``python -m torch_flatten``).

Flatten one subject::

    torch-flatten SEG [--image IMG] --out DIR [--label N] [--device cpu|cuda] [--lam L]
                  [--tets N] [--voxel-size MM] [--mesh PATH] [--h MM] [--max-iter N]
                  [--force] [--no-preview] [--quiet]

Map a template-space volume (labels, a drawn landmark, a statistic map) back onto the
original grid of a flattened subject::

    torch-flatten unflatten RESULT_DIR VOLUME --out OUT.nii.gz [--order 0|1]

One progress line per stage goes to stderr, a one-screen summary at the end to stdout.
Exit status: 0 success, 2 bad input (``torch-flatten: error: <file>: <problem>``), 1
any other failure (meshing, solver, ...).
"""
from __future__ import annotations

import argparse
import os
import sys
import warnings

__all__ = ["main", "build_parser", "build_unflatten_parser"]

PROG = "torch-flatten"


def _err(msg):
    print(f"{PROG}: error: {msg}", file=sys.stderr)


def build_parser():
    p = argparse.ArgumentParser(
        prog=PROG,
        description="Flatten a placenta segmentation (and its image) onto the two-plane "
                    "template. Outputs (DESIGN.md): flat_image/flat_mask/flat_labels/coords "
                    ".nii.gz, mesh_original/mesh_flat .vtu, mesh.npz, metrics.json, "
                    "preview.png. Also: 'torch-flatten unflatten RESULT_DIR VOLUME --out "
                    "OUT' maps a template-space volume back to the original grid.")
    p.add_argument("seg", metavar="SEG", help="segmentation NIfTI (labelmap)")
    p.add_argument("--image", metavar="IMG", help="image NIfTI on the same grid (3D or 4D)")
    p.add_argument("--out", metavar="DIR", required=True, help="output folder (absent or empty)")
    p.add_argument("--label", type=int, default=None, metavar="N",
                   help="placenta label value in SEG (default: any non-zero voxel)")
    p.add_argument("--device", default="cpu", help="cpu or cuda[:n] (default cpu)")
    p.add_argument("--lam", type=float, default=1.0, help="distortion weight (default 1)")
    p.add_argument("--tets", type=int, default=6500, metavar="N",
                   help="target number of tets for fTetWild (default 6500)")
    p.add_argument("--voxel-size", type=float, default=None, metavar="MM",
                   help="template voxel size (default: smallest input voxel size)")
    p.add_argument("--mesh", metavar="PATH",
                   help="use this mesh (mesh.npz of an earlier run, or .vtu) instead of "
                        "meshing: reproducible reruns")
    p.add_argument("--h", type=float, default=None, metavar="MM",
                   help="template half height (default: 95th percentile of the mask's "
                        "distance transform)")
    p.add_argument("--max-iter", type=int, default=None, metavar="N",
                   help="solver iteration cap (default: the solver's)")
    p.add_argument("--swap-sides", action="store_true",
                   help="exchange the fetal and maternal sides of the automatic labelling "
                        "(for a placenta that came out upside down; pair it with --mesh "
                        "OUT/mesh.npz to keep the same mesh)")
    p.add_argument("--force", action="store_true", help="replace a non-empty output folder")
    p.add_argument("--no-preview", action="store_true", help="do not write preview.png")
    p.add_argument("--quiet", action="store_true", help="no progress lines")
    return p


def build_unflatten_parser():
    p = argparse.ArgumentParser(
        prog=f"{PROG} unflatten",
        description="Map a template-space NIfTI volume (e.g. flat_labels.nii.gz, a drawn "
                    "landmark, a statistic map) back onto the original grid of a result "
                    "folder, through its coords.nii.gz.")
    p.add_argument("result", metavar="RESULT_DIR", help="output folder of torch-flatten")
    p.add_argument("volume", metavar="VOLUME", help="NIfTI volume in template space")
    p.add_argument("--out", required=True, metavar="OUT", help="output NIfTI (input grid)")
    p.add_argument("--order", type=int, choices=(0, 1), default=None,
                   help="0 nearest (labels; default for integer volumes), 1 trilinear")
    p.add_argument("--force", action="store_true", help="overwrite OUT")
    return p


def _unflatten(argv):
    import numpy as np

    from .imaging import InputError, load_nifti
    from .resample import map_to_original

    args = build_unflatten_parser().parse_args(argv)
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


def _summary(out):
    m = out["metrics"]
    s = m["seconds"]
    td = m["template_distance_vox"]
    lines = [
        f"{PROG}: wrote {out['out_dir']}",
        f"  mesh        {m['n_verts']} vertices, {m['n_tets']} tets ({m['mesh'].get('source')})",
        f"  solver      {m['iterations']} iterations, "
        f"{'converged' if m['converged'] else 'NOT converged'} ({m.get('stop_reason', '')}), "
        f"|grad| {m['grad_norm']:.3g}, backend {m.get('backend')}, device {m.get('device')}",
        f"  template    h = {m['h_mm']:.2f} mm ({m['h_source']}), grid {tuple(m['template']['shape'])} "
        f"at {m['template']['spacing_mm']:g} mm",
        f"  distance    template distance (voxels) median {td['median']:.2f}, p95 {td['p95']:.2f}, "
        f"max {td['max']:.2f}",
        f"  distortion  above min {m['distortion_above_min']:.4f}, log2 detJ mean "
        f"{m['log2_detJ']['mean']:+.3f} std {m['log2_detJ']['std']:.3f}, flipped {m['flipped_tets']}",
        f"  sides       {_sides_line(m.get('sides', {}))}",
        f"  coords      {m['coords']['voxels']} voxels, {m['coords']['extrapolated_voxels']} "
        "outside the mesh (extrapolated)",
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
    args = build_parser().parse_args(argv)

    from .imaging import InputError
    from .mesh import MeshError
    from .outputs import OutputDirError

    def progress(stage, seconds, msg):
        if not args.quiet:
            print(f"{PROG}: {stage:<9s}{seconds:8.2f} s  {msg}", file=sys.stderr, flush=True)

    def show(message, category, filename, lineno, file=None, line=None):
        print(f"{PROG}: warning: {message}", file=sys.stderr, flush=True)

    opts = {}
    if args.max_iter is not None:
        opts["max_iter"] = args.max_iter
    if args.swap_sides:
        opts["swap_sides"] = True
    with warnings.catch_warnings():
        warnings.simplefilter("always")
        warnings.showwarning = show
        try:
            from .pipeline import flatten_subject

            out = flatten_subject(args.seg, args.image, args.out, label=args.label,
                                  device=args.device, lam=args.lam, target_tets=args.tets,
                                  voxel_size=args.voxel_size, force=args.force,
                                  mesh=args.mesh, h=args.h, progress=progress,
                                  solver_options=opts, preview=not args.no_preview)
        except (InputError, OutputDirError) as exc:
            _err(str(exc))
            return 2
        except MeshError as exc:
            _err(f"{args.mesh or args.seg}: could not flatten the mesh: {exc}")
            return 1
        except ValueError as exc:
            if "device" in str(exc) or "CUDA" in str(exc):
                _err(f"--device {args.device}: {exc}")
                return 2
            _err(f"{args.seg}: {type(exc).__name__}: {exc}")
            return 1
        except KeyboardInterrupt:
            _err("interrupted; nothing written")
            return 130
        except Exception as exc:
            _err(f"{args.seg}: {type(exc).__name__}: {exc}")
            return 1
    print(_summary(out))
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
