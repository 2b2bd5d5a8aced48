#!/usr/bin/env python
"""The GPU measurements in one run, prepared to fit a short device lease.

    bash scripts/gpu_check.sh                       # build with CUDA, CUDA tests first
    python scripts/bench_gpu.py --device cuda --out "$OUT"

Parts (``--parts``, all by default), each timed on ``--device`` and, for the batches,
against the CPU in the same process:

``kernels``  the fused kernels against the torch path (``scripts/bench_kernels.py``).
``batch``    one subject and a batch of ``--batch`` subjects (``flatten_batch``) of about
             ``--subject-size`` tets each, in float32 and float64: wall seconds,
             subjects per minute, iterations, convergence, flipped tets.
``scale``    one solve of a ``--scale-size`` phantom (``benchmark.py scale``).
``cohort``   the cohort runner on ``--cohort`` generated phantom subjects with
             ``--device``: subjects per minute and the share of time per stage, from its
             ``summary.json``.

Every part runs even if an earlier one failed; its error is recorded.  Results go to
``<out>/bench_gpu.json`` and ``<out>/bench_gpu.md``.  On a CPU-only machine
``--device cpu`` runs the same script (small settings test it).
"""
import argparse
import json
import os
import sys
import tempfile
import time
import traceback

import numpy as np
import torch

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))


def _sync(device):
    if str(device).startswith("cuda"):
        torch.cuda.synchronize()


def part_kernels(args):
    import bench_kernels
    out = os.path.join(args.out, "kernels.json")
    dev = "cuda" if str(args.device).startswith("cuda") else "cpu"
    rc = bench_kernels.main(["--device", dev, "--sizes", args.kernel_sizes, "--json", out])
    with open(out) as fh:
        return {"rc": rc, "results": json.load(fh)}


def _subjects(n, size):
    import benchmark
    shapes = ("bowl", "wrap", "fold", "saddle")
    return [benchmark.phantom(shapes[i % 4], size, seed=10 + i)[:2] for i in range(n)]


def _batch_row(meshes, device, dtype):
    import torch_flatten as tf
    tf.flatten_batch(meshes[:1], voxel_size=3.0, device=device, dtype=dtype)   # warm-up
    _sync(device)
    t0 = time.perf_counter()
    res = tf.flatten_batch(meshes, voxel_size=3.0, device=device, dtype=dtype)
    _sync(device)
    wall = time.perf_counter() - t0
    return {"device": str(device), "dtype": str(dtype).replace("torch.", ""),
            "subjects": len(meshes), "tets": int(sum(len(t) for _, t in meshes)),
            "seconds": wall, "subjects_per_minute": 60.0 * len(meshes) / wall,
            "iterations_max": max(r.iterations for r in res),
            "converged": all(r.converged for r in res),
            "flipped": int(sum(r.metrics["flipped_tets"] for r in res))}


def part_batch(args):
    meshes = _subjects(args.batch, args.subject_size)
    rows = []
    devices = [args.device] + (["cpu"] if args.device != "cpu" else [])
    for device in devices:
        for dtype in (torch.float32, torch.float64):
            for n in (1, args.batch):
                rows.append(_batch_row(meshes[:n], device, dtype))
                print(f"  batch {rows[-1]}", flush=True)
    return rows


def part_scale(args):
    import benchmark
    out = os.path.join(args.out, "scale.json")
    rc = benchmark.main(["scale", "--size", args.scale_size, "--device", args.device,
                         "--json", out])
    with open(out) as fh:
        return {"rc": rc, "rows": json.load(fh)}


def part_cohort(args):
    from torch_flatten.cmdline.cohort import main as cohort_main
    from torch_flatten.phantoms import make_phantom, write_phantom
    work = tempfile.mkdtemp(prefix="bench_gpu_cohort_", dir=args.out)
    inputs = os.path.join(work, "in")
    os.makedirs(inputs)
    shapes = ("bowl", "wrap", "fold", "saddle")
    for i in range(args.cohort):
        ph = make_phantom(shapes[i % 4], seed=200 + i, voxel_size=3.0)
        write_phantom(ph, inputs, f"s{i:02d}_{shapes[i % 4]}", surroundings=True)
    out = os.path.join(work, "out")
    t0 = time.perf_counter()
    rc = cohort_main([inputs, "--out", out, "--device", args.device, "--quiet", "--no-resume",
                      "--no-preview"])
    wall = time.perf_counter() - t0
    with open(os.path.join(out, "summary.json")) as fh:
        meta = json.load(fh)["cohort"]
    return {"rc": rc, "wall_s": wall, "subjects": args.cohort, "ok": meta["ok"],
            "suspect": meta.get("suspect", 0), "failed": meta["failed"],
            "subjects_per_minute": meta["subjects_per_minute"],
            "stage_share": meta["stage_share"]}


PARTS = {"kernels": part_kernels, "batch": part_batch, "scale": part_scale,
         "cohort": part_cohort}


def _markdown(results):
    lines = ["# bench_gpu", ""]
    for name, res in results.items():
        lines.append(f"## {name}")
        if "error" in res:
            lines += ["", "FAILED: " + res["error"].splitlines()[-1], ""]
            continue
        lines += ["", f"{res['seconds']:.1f} s", ""]
        value = res["value"]
        if name == "batch":
            lines += ["| device | dtype | subjects | tets | seconds | subjects/min | "
                      "iterations max | converged | flipped |", "|---|---|---|---|---|---|---|---|---|"]
            lines += [f"| {r['device']} | {r['dtype']} | {r['subjects']} | {r['tets']} | "
                      f"{r['seconds']:.2f} | {r['subjects_per_minute']:.1f} | "
                      f"{r['iterations_max']} | {r['converged']} | {r['flipped']} |" for r in value]
        elif name == "cohort":
            share = ", ".join(f"{k} {100 * v:.0f}%" for k, v in value["stage_share"].items())
            lines += [f"rc {value['rc']}, {value['ok']} ok / {value['suspect']} suspect / "
                      f"{value['failed']} failed, {value['subjects_per_minute']:.1f} "
                      f"subjects/min; time per stage: {share}"]
        else:
            lines += ["```", json.dumps(value, indent=1, default=str)[:4000], "```"]
        lines.append("")
    return "\n".join(lines)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    p.add_argument("--out", default="bench_gpu_out")
    p.add_argument("--parts", default=",".join(PARTS),
                   help=f"comma-separated, of {', '.join(PARTS)} (default all)")
    p.add_argument("--batch", type=int, default=32, help="subjects in the batched solve")
    p.add_argument("--subject-size", default="6.5k", help="phantom size per subject")
    p.add_argument("--scale-size", default="1M")
    p.add_argument("--kernel-sizes", default="10000,100000,1000000")
    p.add_argument("--cohort", type=int, default=16, help="subjects in the cohort run")
    args = p.parse_args(argv)
    parts = [s for s in args.parts.split(",") if s]
    unknown = sorted(set(parts) - set(PARTS))
    if unknown:
        p.error(f"unknown parts {unknown}; choose from {sorted(PARTS)}")
    if args.batch < 1 or args.cohort < 1:
        p.error("--batch and --cohort must be >= 1")
    if str(args.device).startswith("cuda") and not torch.cuda.is_available():
        p.error(f"--device {args.device}: torch sees no CUDA device")
    os.makedirs(args.out, exist_ok=True)
    results = {}
    for name in parts:
        print(f"{name} ...", flush=True)
        t0 = time.perf_counter()
        try:
            results[name] = {"value": PARTS[name](args)}
        except Exception:                     # the other parts still run
            results[name] = {"error": traceback.format_exc()}
            print(results[name]["error"], file=sys.stderr, flush=True)
        results[name]["seconds"] = time.perf_counter() - t0
        with open(os.path.join(args.out, "bench_gpu.json"), "w") as fh:
            json.dump({"device": args.device, "torch": torch.__version__,
                       "cuda": torch.version.cuda, "results": results}, fh, indent=1,
                      default=str)
    text = _markdown(results)
    with open(os.path.join(args.out, "bench_gpu.md"), "w") as fh:
        fh.write(text + "\n")
    print(text)
    return 1 if any("error" in r for r in results.values()) else 0


if __name__ == "__main__":
    sys.exit(main())
