"""The cohort command line: ``torch-flatten cohort`` and ``scripts/flatten_cohort.py``
(:func:`build_parser`, :func:`main`; docs/cohort.md)::

    python scripts/flatten_cohort.py [INPUT] [--out DIR] [--device cpu|cuda] [--workers N]
        [--batch-size B] [--no-resume] [--lam L] [--tets N] [--label N] [--voxel-size MM]
        [--h MM] [--threshold T] [--max-iter N] [--tol T] [--method M]
        [--dtype float64|float32] [--no-preview]
        [--swap-sides IDS] [--demo-dir DIR] [--dist-timeout S] [--quiet]

INPUT is a folder or a CSV manifest (:func:`torch_flatten.subjects.discover`); without INPUT a small demo cohort
of phantoms is generated and flattened.  Under ``torchrun`` the sorted subject list is
sharded by rank (subject ``i`` goes to rank ``i % WORLD_SIZE``) and rank 0 writes the
merged summary after a barrier (:mod:`torch_flatten.cohort_dist`).  The work of one rank
is :func:`torch_flatten.cohort.run_cohort`.

Exit status: 0 all subjects ok, 1 some failed, 3 none failed but some were flagged
``suspect`` by the quality check (written; status and reasons in the summary), 2 bad usage
or input listing, 130 interrupted (SIGINT; what was done is written and kept).
"""
from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import sys
import time

from ..cohort import PROG, run_cohort
from ..cohort_cache import DTYPES, CohortOptions
from ..cohort_dist import Dist, clean_stale_staging, dist_env, out_lock, rank_file
from ..cohort_summary import (cohort_stats, format_table, reconcile, write_report,
                              write_summary)
from ..errors import InputError
from ..subjects import ListingError, check_layout, discover, discover_folder

__all__ = ["build_parser", "main", "make_demo", "EXIT_OK", "EXIT_FAILED", "EXIT_USAGE",
           "EXIT_SUSPECT", "EXIT_INTERRUPTED"]

EXIT_OK, EXIT_FAILED, EXIT_USAGE, EXIT_SUSPECT, EXIT_INTERRUPTED = 0, 1, 2, 3, 130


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
    from ..optim import DIRECTIONS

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
               "CSV with columns id,seg,image[,landmark] (paths relative to the CSV; landmark: "
               "'x,y,z' world mm or a mask file, fixing the flat map's in-plane frame). Ids: "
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
    p.add_argument("--dtype", default="float64", choices=DTYPES,
                   help="solver precision (default float64; float32 converges to a "
                        "tolerance that means the same, docs/solver.md); part of the "
                        "options resume checks, so float32 and float64 results never mix")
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
    solver["dtype"] = args.dtype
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
    from ..phantoms import make_cohort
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
    world, rank, local_rank, local_world = dist_env()
    workers = (args.workers if args.workers is not None
               else _default_workers(local_world))
    if args.batch_size is None:
        args.batch_size = 8 if str(args.device).startswith("cuda") else 1
    out = os.path.abspath(args.out)
    if os.path.exists(out) and not os.path.isdir(out):
        _err(f"{out}: output path exists and is not a folder")
        return EXIT_USAGE
    try:
        with Dist(args.dist_timeout) as dist:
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
    with out_lock(out, dist):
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
    mine = rank_file(out, rank, world)
    os.makedirs(os.path.dirname(mine), exist_ok=True)
    with contextlib.suppress(FileNotFoundError):
        os.unlink(mine)
    dist.barrier()                   # no rank reads a stale file of another
    res = run_cohort(subjects, out, options, device=device, workers=workers,
                     batch_size=args.batch_size, resume=args.resume, rank=rank,
                     world_size=world, quiet=args.quiet)
    from ..outputs import write_json
    write_json(mine, {"records": res["records"], "wall_seconds": res["wall_seconds"],
                      "processed": res["processed"], "interrupted": res["interrupted"]})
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


def _merge(args, out, world, subjects, input_desc, options, workers, t0):
    """Rank 0: read every rank's records, write summary.csv/json, report.md/png, print."""
    import torch
    records, processed, interrupted = [], 0, False
    for r in range(world):
        with open(rank_file(out, r, world)) as fh:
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
