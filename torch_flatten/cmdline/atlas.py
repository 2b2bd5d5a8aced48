"""``torch-flatten atlas COHORT_OUT --out ATLAS [--frame mm|radius] [--spacing S]
[--include-suspect] [--force] [--no-picture] [--quiet]``: build a cohort atlas
(:func:`torch_flatten.atlas.build_atlas`) and write it (docs/atlas.md).

Exit status: 0 written; 2 a missing folder or one that is not a cohort output, no usable
subject, a bad option or an output folder that cannot be used
(``torch-flatten atlas: error: <path or option>: <problem>``), checked before any
resampling; 1 any other failure (a write that failed names the file; the output folder
is left as it was); 130 interrupted (nothing written).
"""
from __future__ import annotations

import argparse
import math
import sys

__all__ = ["main", "build_parser"]

PROG = "torch-flatten atlas"
_OPTION = {"frame": "--frame", "spacing": "--spacing", "out_dir": "--out"}


def _positive(text):
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not (math.isfinite(v) and v > 0):
        raise argparse.ArgumentTypeError(f"must be a finite number > 0 (got {text})")
    return v


def build_parser(prog=PROG):
    p = argparse.ArgumentParser(
        prog=prog,
        description="Resample every ok subject of a cohort output folder onto one common "
                    "grid and write the per-voxel mean, std (ddof 1) and count maps "
                    "(mean/std/count .nii.gz), the per-subject stack (stack.npy, "
                    "S x X x Y x Z [x T], NaN outside each subject), subjects.csv and "
                    "atlas.json (subjects used and left out, with the reason) and "
                    "atlas.png. See docs/atlas.md.",
        epilog="Exit status 0: written; 2: missing or not a cohort folder, no usable "
               "subject, bad option or output folder; 1: any other failure; 130: "
               "interrupted.")
    p.add_argument("cohort", metavar="COHORT_OUT", help="output folder of torch-flatten "
                                                        "cohort / flatten_cohort.py")
    p.add_argument("--out", required=True, metavar="ATLAS",
                   help="output folder: absent or empty (with --force: a previous atlas)")
    p.add_argument("--frame", choices=("mm", "radius"), default="mm",
                   help="mm: template millimetres as they are (default); radius: x, y from "
                        "each placenta's in-plane centroid in units of its radius, z in "
                        "units of its h")
    p.add_argument("--spacing", type=_positive, default=None, metavar="S",
                   help="common voxel size: mm (frame mm), or a fraction of the radius "
                        "(x, y) and of h (z) (frame radius); default: the finest subject's")
    p.add_argument("--include-suspect", action="store_true",
                   help="also use the subjects the quality check flagged suspect")
    p.add_argument("--force", action="store_true",
                   help="replace an output folder that holds a previous atlas (and nothing "
                        "else)")
    p.add_argument("--no-picture", action="store_true", help="do not write atlas.png")
    p.add_argument("--quiet", action="store_true", help="no progress lines")
    return p


def _err(prog, msg):
    print(f"{prog}: error: {msg}", file=sys.stderr, flush=True)


def main(argv=None, prog=PROG) -> int:
    """Run ``torch-flatten atlas``; returns the exit status."""
    import os

    from ..atlas import _write_files, build_atlas, list_subjects, staged_atlas_dir
    from ..errors import ArgumentError, InputError
    from ..outputs import OutputWriteError

    args = build_parser(prog).parse_args(argv)

    def progress(msg):
        if not args.quiet:
            print(f"{prog}: {msg}", file=sys.stderr, flush=True)

    try:
        list_subjects(args.cohort)              # a bad cohort folder fails before staging
        with staged_atlas_dir(args.out, args.force, args.cohort) as stage:
            atlas = build_atlas(args.cohort, frame=args.frame, spacing=args.spacing,
                                include_suspect=args.include_suspect,
                                stack_path=os.path.join(stage, "stack.npy"),
                                progress=progress)
            _write_files(atlas, stage, stack_written=True, picture=not args.no_picture)
            atlas.stack = None                   # unmap before the folder is renamed
    except InputError as exc:                   # OutputDirError included
        _err(prog, str(exc))
        return 2
    except ArgumentError as exc:
        _err(prog, f"{_OPTION.get(exc.name, exc.name)}: {exc.problem}")
        return 2
    except OutputWriteError as exc:
        _err(prog, str(exc))
        return 1
    except KeyboardInterrupt:
        _err(prog, "interrupted; nothing written")
        return 130
    g = atlas.grid
    print(f"{prog}: wrote {args.out}: {len(atlas.subjects)} subjects used, "
          f"{len(atlas.left_out)} left out; grid {g.shape} at "
          f"{', '.join(f'{s:.4g}' for s in g.spacing)} ({g.units})"
          + ("" if atlas.frames is None else f", {atlas.frames} frames"))
    for r in atlas.left_out:
        print(f"  left out  {r.id}: {r.reason}")
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
