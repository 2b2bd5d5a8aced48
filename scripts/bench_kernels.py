#!/usr/bin/env python
"""Fused kernels (torch_flatten._C) vs the pure-torch path, side by side in one process.

Times, at 10k / 100k / 1M tets (``--sizes``):
- ``energy+grad``: symmetric Dirichlet densities and the vertex gradient of
  ``sum_k w_k D_k``: fused = ``torch_flatten_C.sd_density`` + ``sd_density_backward``;
  torch = ``sd_density_reference`` + ``sd_density_backward_reference``;
- ``energy+grad 1-pass``: fused ``torch_flatten_C.sd_energy_and_grad`` (one pass) against
  the same torch path;
- ``flip_free_step``: ``torch_flatten_C.flip_free_step`` vs ``flip_free_step_reference``;
- ``sd_hessian_frames``: the projected Newton eigensystem, ``torch_flatten_C.sd_hessian_frames``
  vs ``sd_projected_hessian_frames`` (``rotation_svd3``);
on CPU, and on CUDA when available (``--device``).  Reports median times, the ratio
torch/fused, and the fused kernels' achieved bandwidth against a large tensor copy
measured in the same run.

Byte model (compulsory traffic of one fused evaluation, s = sizeof(dtype)):
per tet 32 B of indices, 9 s of rest_inv and 12 s of gathered coordinates are read;
sd_density writes s per tet; sd_density_backward also reads s (grad_density) per tet and
writes 3 s per vertex; sd_energy_and_grad reads s (weight) per tet and writes 3 s per
vertex; flip_free_step reads 32 B + 24 s per tet (coordinates and direction) and writes 8 B;
sd_hessian_frames reads 32 B + 22 s per tet and writes 36 s.
Intermediate buffers (the (K, 4, 3) corner gradients of the deterministic CPU gather) are
*not* counted, so the figure is a lower bound of the real traffic.  The copy reference
counts read + write.

Meshes: a structured Kuhn grid (6 tets per cube, slab 4:3:1 like a placenta), jittered,
positively oriented, deformed by a smooth bend + shear + noise; ``--shuffle`` permutes
vertices and tets at random (worst-case locality, like an unsorted mesher output).

``--solver``: also runs ``torch_flatten.flatten_mesh(verts, tets, method="gd", tol=0,
max_iter=300)`` on a ~20k-tet curved slab phantom with and without the kernels (toggled
by monkeypatching ``torch_flatten._ext.has_kernel``).

Usage: ``python scripts/bench_kernels.py [--device cpu|cuda|all] [--sizes 10000,100000,1000000]
[--dtype float64] [--ops energy,bound,frames] [--json PATH] [--solver]``; the eigensystem
alone on one thread: ``python scripts/bench_kernels.py --device cpu --ops frames --threads 1
--sizes 3000,30000,300000``.
"""
from __future__ import annotations

import argparse
import itertools
import json
import math
import platform
import statistics
import sys
import time

import torch

from torch_flatten import _ext  # noqa: E402
from torch_flatten.step_bound import flip_free_step_reference  # noqa: E402
from torch_flatten.symmetric_dirichlet import (edge_matrices,  # noqa: E402
                                               sd_density_backward_reference,
                                               sd_density_reference,
                                               sd_projected_hessian_frames)

# Groups of cases selectable with --ops.
OPS = {"energy+grad": "energy", "energy+grad 1-pass": "energy", "flip_free_step": "bound",
       "sd_hessian_frames": "frames"}


# ---- inputs ------------------------------------------------------------------------------
def grid_mesh(n_tets: int, dtype=torch.float64, seed=0, shuffle=False):
    """(verts, tets, rest_inv, weights) of a deformed Kuhn grid with about n_tets tets."""
    g = torch.Generator().manual_seed(seed)
    cells = max(1, round(n_tets / 6))
    nz = max(1, round((cells / 12) ** (1 / 3)))
    ny = max(1, round(3 * nz))
    nx = max(1, round(cells / (ny * nz)))
    idx = torch.arange((nx + 1) * (ny + 1) * (nz + 1)).reshape(nx + 1, ny + 1, nz + 1)
    corners = torch.stack([idx[dx:nx + dx, dy:ny + dy, dz:nz + dz].reshape(-1)
                           for dx in (0, 1) for dy in (0, 1) for dz in (0, 1)], 1)
    kuhn = []
    for perm in itertools.permutations(range(3)):
        p, path = [0, 0, 0], [0]
        for ax in perm:
            p[ax] = 1
            path.append(p[0] * 4 + p[1] * 2 + p[2])
        kuhn.append(path)
    tets = corners[:, torch.tensor(kuhn)].reshape(-1, 4)
    gx, gy, gz = torch.meshgrid(torch.arange(nx + 1.0, dtype=torch.float64),
                                torch.arange(ny + 1.0, dtype=torch.float64),
                                torch.arange(nz + 1.0, dtype=torch.float64), indexing="ij")
    rest = torch.stack([gx, gy, gz], -1).reshape(-1, 3)
    rest += 0.2 * (torch.rand(rest.shape, generator=g, dtype=torch.float64) - 0.5)
    if shuffle:
        perm = torch.randperm(rest.shape[0], generator=g)
        inv = torch.empty_like(perm)
        inv[perm] = torch.arange(perm.numel())
        rest = rest[perm]
        tets = inv[tets][torch.randperm(tets.shape[0], generator=g)]
    e = edge_matrices(rest, tets)
    neg = torch.linalg.det(e) < 0
    tets[neg, 2], tets[neg, 3] = tets[neg, 3].clone(), tets[neg, 2].clone()
    rest_inv = torch.linalg.inv(edge_matrices(rest, tets))
    x = rest.clone()
    span = x[:, 0].max().clamp_min(1.0)
    x[:, 2] += 0.2 * x[:, 0] ** 2 / span
    x[:, 0] += 0.2 * x[:, 1]
    x += 0.02 * (torch.rand(x.shape, generator=g, dtype=torch.float64) - 0.5)
    w = torch.linalg.det(edge_matrices(rest, tets)).abs() / 6.0
    w /= w.sum()
    direction = torch.randn(x.shape, generator=g, dtype=torch.float64)
    return (x.to(dtype), tets, rest_inv.to(dtype), w.to(dtype), direction.to(dtype))


# ---- timing ------------------------------------------------------------------------------
def _sync(device):
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def median_time(fn, device, budget_s=1.0, min_reps=3, max_reps=25):
    """Median wall time (s) of fn() after one warm-up, repeating within budget_s."""
    fn()
    _sync(device)
    times = []
    t_start = time.perf_counter()
    while len(times) < max_reps and (len(times) < min_reps
                                     or time.perf_counter() - t_start < budget_s):
        t0 = time.perf_counter()
        fn()
        _sync(device)
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def paired_times(f_a, f_b, device, budget_s=1.0, min_reps=5, max_reps=30):
    """Medians and minima (s) of f_a() and f_b(), timed alternately after a warm-up.

    Alternating keeps both paths under the same load when the machine is shared (other
    processes competing for the cores shift both medians alike, not just one).
    """
    f_a(); f_b()
    _sync(device)
    ta, tb = [], []
    t_start = time.perf_counter()
    while len(ta) < max_reps and (len(ta) < min_reps
                                  or time.perf_counter() - t_start < budget_s):
        for f, acc in ((f_a, ta), (f_b, tb)):
            t0 = time.perf_counter()
            f()
            _sync(device)
            acc.append(time.perf_counter() - t0)
    return statistics.median(ta), statistics.median(tb), min(ta), min(tb)


def copy_bandwidth(device, nbytes=256 << 20):
    """Bytes/s of a large tensor copy (read + write counted)."""
    src = torch.empty(nbytes // 8, dtype=torch.float64, device=device).uniform_()
    dst = torch.empty_like(src)
    t = median_time(lambda: dst.copy_(src), device, budget_s=0.5, min_reps=5)
    return 2 * nbytes / t


# ---- benchmark ---------------------------------------------------------------------------
def bench_device(device, sizes, dtype, shuffle, budget_s, ops=("energy", "bound", "frames")):
    C = torch.ops.torch_flatten_C
    s = torch.finfo(dtype).bits // 8
    bw = copy_bandwidth(device)
    rows = []
    for n in sizes:
        x, tets, ri, w, p = (t.to(device) for t in grid_mesh(n, dtype, shuffle=shuffle))
        k, nv = tets.shape[0], x.shape[0]

        def torch_eg():
            d = sd_density_reference(x, tets, ri)
            g = sd_density_backward_reference(w, x, tets, ri)
            return d, g

        def fused_eg():
            return C.sd_density(x, tets, ri), C.sd_density_backward(w, x, tets, ri)

        def fused_1pass():
            return C.sd_energy_and_grad(x, tets, ri, w)

        per_tet = 32 + 21 * s
        cases = [
            ("energy+grad", torch_eg, fused_eg,
             k * (per_tet + s) + k * (per_tet + s) + 3 * s * nv),
            ("energy+grad 1-pass", torch_eg, fused_1pass, k * (per_tet + s) + 3 * s * nv),
            ("flip_free_step", lambda: flip_free_step_reference(x, p, tets),
             lambda: C.flip_free_step(x, p, tets), k * (32 + 24 * s + 8)),
            ("sd_hessian_frames", lambda: sd_projected_hessian_frames(x, tets, ri, w),
             lambda: C.sd_hessian_frames(x, tets, ri, w, True), k * (32 + 58 * s)),
        ]
        for name, f_torch, f_fused, nbytes in cases:
            if OPS[name] not in ops:
                continue
            t_torch, t_fused, m_torch, m_fused = paired_times(f_torch, f_fused, device,
                                                              budget_s)
            rows.append(dict(device=device.type, dtype=str(dtype).replace("torch.", ""),
                             op=name, tets=k, verts=nv, torch_ms=1e3 * t_torch,
                             fused_ms=1e3 * t_fused, ratio=t_torch / t_fused,
                             torch_min_ms=1e3 * m_torch, fused_min_ms=1e3 * m_fused,
                             ratio_of_min=m_torch / m_fused,
                             fused_GBps=nbytes / t_fused / 1e9,
                             copy_GBps=bw / 1e9, frac_of_copy=nbytes / t_fused / bw))
        del x, tets, ri, w, p
    return rows


def bench_solver(n_tets=20000, max_iter=300):
    """flatten_mesh(method="gd", tol=0, max_iter) with and without the kernels."""
    try:
        import torch_flatten
        from torch_flatten.phantoms import curved_slab_mesh
        flatten_mesh = torch_flatten.flatten_mesh
    except (ImportError, AttributeError) as exc:
        print(f"solver benchmark skipped: {exc}")
        return []
    spacing = 6.0 * math.sqrt(3800.0 / n_tets)
    verts, tets, _ = curved_slab_mesh(spacing=spacing, layers=3)
    out = []
    real_has_kernel = _ext.has_kernel

    def timed(n_iter):
        t0 = time.perf_counter()
        res = flatten_mesh(verts, tets, method="gd", tol=0, max_iter=n_iter)
        return res, time.perf_counter() - t0

    for label, patch in (("fused", None), ("torch", lambda device: False)):
        if patch is not None:
            _ext.has_kernel = patch
        try:
            _, t_setup = timed(1)       # labels, h, alignment, 1 iteration: same both ways
            res, dt = timed(max_iter)
        finally:
            _ext.has_kernel = real_has_kernel
        hist = getattr(res, "history", None)
        energy = (float(hist[-1]["energy"]) if hist and isinstance(hist[-1], dict)
                  and "energy" in hist[-1] else None)
        out.append(dict(path=label, tets=int(len(tets)), iterations=int(res.iterations),
                        seconds=dt, setup_seconds=t_setup,
                        per_iter_ms=1e3 * (dt - t_setup) / max(1, res.iterations - 1),
                        energy=energy))
    return out


def markdown(rows, solver_rows, header):
    lines = [header, ""]
    if rows:
        lines += [
             "| device | dtype | op | tets | torch ms (median) | fused ms (median) | "
             "torch/fused | torch/fused of minima | fused GB/s | % of copy BW |",
             "|---|---|---|---:|---:|---:|---:|---:|---:|---:|"]
    for r in rows:
        lines.append(f"| {r['device']} | {r['dtype']} | {r['op']} | {r['tets']:,} | "
                     f"{r['torch_ms']:.2f} | {r['fused_ms']:.2f} | {r['ratio']:.1f}x | "
                     f"{r['ratio_of_min']:.1f}x | "
                     f"{r['fused_GBps']:.2f} | {100 * r['frac_of_copy']:.0f}% |")
    bws = sorted({(r["device"], round(r["copy_GBps"], 2)) for r in rows})
    lines.append("")
    lines += [f"Reference copy bandwidth on {d}: {b:.2f} GB/s (read + write)." for d, b in bws]
    if solver_rows:
        lines += ["", "flatten_mesh(method='gd', tol=0): total seconds; per-iteration ms "
                  "excludes the setup (labels, h, alignment) timed by a 1-iteration run.", "",
                  "| solver path | tets | iterations | seconds | ms / iteration | final energy |",
                  "|---|---:|---:|---:|---:|---:|"]
        for r in solver_rows:
            e = f"{r['energy']:.10g}" if r["energy"] is not None else "-"
            lines.append(f"| {r['path']} | {r['tets']:,} | {r['iterations']} | "
                         f"{r['seconds']:.2f} | {r['per_iter_ms']:.1f} | {e} |")
        if len(solver_rows) == 2:
            a, b = solver_rows
            lines.append("")
            lines.append(f"Solver speed-up with kernels: {b['seconds'] / a['seconds']:.2f}x "
                         f"total, {b['per_iter_ms'] / a['per_iter_ms']:.2f}x per iteration")
    return "\n".join(lines)


def main(argv=None):
    ap = argparse.ArgumentParser(description="Fused kernels vs pure torch (torch_flatten)")
    ap.add_argument("--device", default="all", choices=["cpu", "cuda", "all"],
                    help="cpu, cuda, or all available (default)")
    ap.add_argument("--sizes", default="10000,100000,1000000",
                    help="comma-separated tet counts (default 10k, 100k, 1M)")
    ap.add_argument("--dtype", default="float64", choices=["float64", "float32"])
    ap.add_argument("--ops", default="energy,bound,frames",
                    help="comma-separated groups: energy (sd_density + backward, one pass), "
                         "bound (flip_free_step), frames (sd_hessian_frames)")
    ap.add_argument("--shuffle", action="store_true",
                    help="random vertex and tet order (worst-case locality)")
    ap.add_argument("--budget", type=float, default=1.0,
                    help="seconds of repeats per measurement (median of >= 3)")
    ap.add_argument("--threads", type=int, default=None, help="torch.set_num_threads")
    ap.add_argument("--solver", action="store_true",
                    help="also time flatten_mesh(method='gd', tol=0, max_iter=300), "
                         "~20k tets, with and without kernels")
    ap.add_argument("--solver-iters", type=int, default=300)
    ap.add_argument("--json", default=None, help="also write the results to this JSON file")
    args = ap.parse_args(argv)

    if not _ext.extension_loaded():
        print("torch_flatten._C is not built (or TORCH_FLATTEN_NO_EXT is set): nothing to "
              "compare; build with pip install --no-build-isolation -e .")
        return 1
    if args.threads:
        torch.set_num_threads(args.threads)
    dtype = getattr(torch, args.dtype)
    sizes = [int(v) for v in args.sizes.split(",") if v.strip()]
    devices = []
    if args.device in ("cpu", "all"):
        devices.append(torch.device("cpu"))
    if args.device in ("cuda", "all"):
        if torch.cuda.is_available() and _ext.has_kernel(torch.device("cuda")):
            devices.append(torch.device("cuda"))
        elif args.device == "cuda":
            print("CUDA requested but unavailable (no GPU, or _C built without CUDA)")
            return 1
    rows = []
    for dev in devices:
        rows += bench_device(dev, sizes, dtype, args.shuffle, args.budget,
                             tuple(o.strip() for o in args.ops.split(",")))
    solver_rows = bench_solver(max_iter=args.solver_iters) if args.solver else []
    cpu = platform.processor() or platform.machine()
    header = (f"## torch_flatten kernels: torch {torch.__version__}, {cpu}, "
              f"{torch.get_num_threads()} CPU threads"
              + (f", {torch.cuda.get_device_name()}" if any(d.type == 'cuda' for d in devices)
                 else "")
              + (", shuffled meshes" if args.shuffle else ""))
    print(markdown(rows, solver_rows, header))
    if args.json:
        with open(args.json, "w") as fh:
            json.dump({"torch": torch.__version__, "threads": torch.get_num_threads(),
                       "shuffle": args.shuffle, "rows": rows, "solver": solver_rows},
                      fh, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
