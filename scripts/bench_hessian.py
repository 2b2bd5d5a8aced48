#!/usr/bin/env python
"""Fused projected-Hessian-vector kernel vs the pure-torch reference, in one process.

- HVP: ``torch.ops.torch_flatten_C.sd_hessian_vector`` against
  ``sd_hessian_vector_reference`` on the same frames (``sd_projected_hessian_frames`` of
  a jittered, bent Kuhn grid), at 10k / 100k / 1M tets (``--sizes``); median of
  ``--repeats`` runs after one warm-up; the max relative difference is printed too.
- ``--solver``: ``torch_flatten.flatten_mesh(verts, tets, voxel_size=2.0,
  method="newton")`` on a ~25k-tet curved slab phantom with the kernels and with
  ``torch_flatten._ext.has_kernel`` monkeypatched to False (every kernel off), and with
  only the HVP kernel off (iterations, seconds; after an untimed warm-up solve).

Usage: ``python scripts/bench_hessian.py [--sizes 10000,100000,1000000] [--dtype float64]
[--repeats 5] [--solver] [--threads N]``
"""
from __future__ import annotations

import argparse
import statistics
import time

import numpy as np
import torch

from bench_kernels import grid_mesh  # noqa: E402 (beside this script)

import torch_flatten  # noqa: E402
from torch_flatten import _ext, ops  # noqa: E402
from torch_flatten.phantoms import curved_slab_mesh
from torch_flatten.symmetric_dirichlet import (sd_hessian_vector_reference,  # noqa: E402
                                               sd_projected_hessian_frames)


def median_time(fn, repeats):
    fn()
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return statistics.median(ts)


def bench_hvp(sizes, dtype, repeats):
    C = torch.ops.torch_flatten_C
    print(f"HVP, {dtype}, {torch.get_num_threads()} threads, median of {repeats}")
    print(f"{'tets':>9} {'verts':>8} {'fused ms':>9} {'torch ms':>9} {'torch/fused':>11} "
          f"{'max rel diff':>12}")
    for n in sizes:
        x, tets, ri, w, _ = grid_mesh(n)             # the kernel benchmark's mesh
        fr = [f.to(dtype) for f in sd_projected_hessian_frames(x, tets, ri, w)]
        v = torch.randn(x.shape, generator=torch.Generator().manual_seed(1),
                        dtype=torch.float64).to(dtype)
        tf = median_time(lambda: C.sd_hessian_vector(v, tets, *fr), repeats)
        tr = median_time(lambda: sd_hessian_vector_reference(v, tets, *fr), repeats)
        a = C.sd_hessian_vector(v, tets, *fr)
        b = sd_hessian_vector_reference(v, tets, *fr)
        rel = float((a - b).abs().max() / b.abs().max())
        print(f"{tets.shape[0]:>9} {v.shape[0]:>8} {tf * 1e3:>9.2f} {tr * 1e3:>9.2f} "
              f"{tr / tf:>11.2f} {rel:>12.1e}", flush=True)
        del fr, v, a, b


def bench_solver(spacing):
    verts, tets, _ = curved_slab_mesh(spacing=spacing)
    print(f"flatten_mesh(method='newton', voxel_size=2.0): curved slab, "
          f"{len(verts)} verts, {len(tets)} tets")
    real_kernel, real_has = ops._kernel, _ext.has_kernel
    cases = [("kernels on", lambda: None),
             ("HVP kernel off", lambda: setattr(ops, "_kernel", lambda n, d: None
                                               if n == "sd_hessian_vector" else real_kernel(n, d))),
             ("all kernels off", lambda: setattr(_ext, "has_kernel", lambda d: False))]
    # untimed warm-up: the first solve in a process pays ~1 s of one-time costs
    torch_flatten.flatten_mesh(verts, tets, voxel_size=2.0, method="newton", max_iter=1)
    res = {}
    for name, patch in cases:
        patch()
        try:
            t0 = time.perf_counter()
            r = torch_flatten.flatten_mesh(verts, tets, voxel_size=2.0, method="newton")
            dt = time.perf_counter() - t0
        finally:
            ops._kernel, _ext.has_kernel = real_kernel, real_has
        res[name] = (r, dt)
        d = np.abs(r.verts - res["kernels on"][0].verts).max()
        print(f"  {name:>16}: {r.iterations:3d} iterations, {dt:7.2f} s, "
              f"max |dverts| vs on {d:.1e}, h {r.h:.9f}", flush=True)
    on = res["kernels on"][1]
    for name in ("HVP kernel off", "all kernels off"):
        print(f"  {name} / on: {res[name][1] / on:.2f}x")


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="10000,100000,1000000")
    ap.add_argument("--dtype", default="float64", choices=["float64", "float32"])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--solver", action="store_true")
    ap.add_argument("--spacing", type=float, default=2.3, help="phantom spacing (2.3: ~25k tets)")
    ap.add_argument("--threads", type=int, default=None)
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    if not _ext.extension_loaded() or not hasattr(torch.ops.torch_flatten_C, "sd_hessian_vector"):
        raise SystemExit("torch_flatten._C with sd_hessian_vector is not built")
    sizes = [int(s) for s in args.sizes.split(",") if s]
    if sizes:
        bench_hvp(sizes, getattr(torch, args.dtype), args.repeats)
    if args.solver:
        bench_solver(args.spacing)


if __name__ == "__main__":
    main()
