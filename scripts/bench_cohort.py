#!/usr/bin/env python
"""End-to-end cohort throughput, one mesher against another on the same phantom cohort.

    python scripts/bench_cohort.py --voxel 3 --n 4 --meshers lattice ftetwild
    python scripts/bench_cohort.py --voxel 1.5,1.5,4 --n 4 --meshers lattice ftetwild

Writes ``--n`` full-size phantoms (bowl, wrap, fold, saddle, ...) on the given grid, runs
``torch-flatten cohort`` on them once per mesher (fresh output folder, default workers),
and prints subjects/minute and the share of time per stage from each run's
``summary.json``, with the ratio to the first mesher.  Run both in one call: the machine
is shared, so only the ratio means much.
"""
import argparse
import json
import os
import sys
import tempfile
import time


def make_inputs(folder, n, voxel):
    from torch_flatten.phantoms import make_phantom, write_phantom
    shapes = ("bowl", "wrap", "fold", "saddle")
    for i in range(n):
        ph = make_phantom(shapes[i % 4], seed=100 + i, voxel_size=voxel)
        write_phantom(ph, folder, f"s{i:02d}_{shapes[i % 4]}", surroundings=True)


def run(folder, out, mesher, extra):
    from torch_flatten.cmdline.cohort import main
    t0 = time.perf_counter()
    rc = main([folder, "--out", out, "--mesher", mesher, "--quiet", "--no-resume", *extra])
    wall = time.perf_counter() - t0
    with open(os.path.join(out, "summary.json")) as fh:
        meta = json.load(fh)["cohort"]
    return {"mesher": mesher, "rc": rc, "wall_s": wall, "ok": meta["ok"],
            "suspect": meta.get("suspect", 0), "failed": meta["failed"],
            "subjects_per_minute": meta["subjects_per_minute"],
            "stage_share": meta["stage_share"]}


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--voxel", default="3", help="voxel size mm: one number or X,Y,Z")
    p.add_argument("--n", type=int, default=4)
    p.add_argument("--meshers", nargs="+", default=["lattice", "ftetwild"])
    p.add_argument("--work", default=None, help="folder for inputs and outputs (temp)")
    a, extra = p.parse_known_args(argv)
    v = [float(x) for x in a.voxel.split(",")]
    voxel = v[0] if len(v) == 1 else tuple(v)
    work = a.work or tempfile.mkdtemp(prefix="bench_cohort_")
    inp = os.path.join(work, "in")
    make_inputs(inp, a.n, voxel)
    rows = [run(inp, os.path.join(work, f"out_{m}"), m, extra) for m in a.meshers]
    base = rows[0]["subjects_per_minute"] or float("nan")
    print(f"{a.n} subjects at {a.voxel} mm (inputs and outputs in {work})")
    print("| mesher | ok / suspect / failed | wall s | subjects/min | vs first | "
          "tets share | solve share |")
    print("|---|---|---|---|---|---|---|")
    for r in rows:
        spm = r["subjects_per_minute"] or float("nan")
        print(f"| {r['mesher']} | {r['ok']} / {r['suspect']} / {r['failed']} | "
              f"{r['wall_s']:.1f} | {spm:.2f} | {spm / base:.2f}x | "
              f"{r['stage_share'].get('tets', 0):.0%} | {r['stage_share'].get('solve', 0):.0%} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
