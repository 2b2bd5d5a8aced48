#!/usr/bin/env python
"""torch_flatten benchmarks, side by side in one process (ratios, not absolute claims).

Subcommands
-----------
``paper``    the paper's setting: one full-size phantom at ~6,500 and ~25,000 tets; plain
             descent (the paper's method) vs the fixed-Laplacian direction vs the default
             (projected Newton): iterations, seconds, final energy, template distance
             (median/max, voxels), distortion above minimum.
``solver``   a family of phantoms (bowl, wrap, fold, saddle, tube) at ~3k / ~25k / ~250k
             tets: iterations and seconds to the paper's criterion (|grad| < 1e-4) for
             every direction; speed-up of each over plain descent.
``slim``     against libigl's SLIM (``pip install libigl``): the same injective but
             distorted start (a phantom twisted 90 degrees about its long axis and
             compressed), each timed to E - 6 < 1e-3 of the volume-weighted symmetric
             Dirichlet energy, in wall and process CPU seconds (SLIM runs on one thread
             whatever ``--threads``); ``--load N`` runs N CPU-bound processes alongside.
``scale``    one large phantom (default ~1M tets): time (wall and CPU seconds of the solve,
             CPU seconds of the mesh build), iterations and peak memory (RSS);
             ``--preconditioner`` picks the solver's (``auto``, ``lu``, ``amg``).
``kernels``  fused kernels vs the torch path (``scripts/bench_kernels.py``).
``firstcall`` the first solve in a fresh process against the second (CPU seconds), in
             child processes that alternate the shipped ops with torch's own first-call
             path (``torch.library``'s lazy ``torch._dynamo`` import and ``torch._check``'s
             sympy import put back).
``profile``  where a default solve spends its time (CPU seconds of the process, robust on
             a busy machine; use ``--threads 1``), per iteration (eigensystem, CG
             Hessian products and their count, preconditioner, line search, bound,
             Python overhead) and the whole solve as a multiple of one energy-and-gradient
             evaluation of the same mesh, measured in the same process.  Runs under
             ``cProfile`` on function names that exist in earlier versions too, so
             ``PYTHONPATH=<other checkout> python scripts/benchmark.py profile`` gives the
             "before" figures of another tree.
``families`` the meshes that the image pipeline makes of every phantom family (NIfTI ->
             mask -> lattice mesh, ``--tets`` each, ``--seeds``), solved as
             ``flatten_subject`` solves them, with the local solves off and on, alternated
             ``--repeat`` times in this process: Newton and local iterations, CG
             iterations, and the solve (CPU seconds, the fastest run) as a multiple of one
             energy-and-gradient evaluation (autograd) of the same mesh.  ``--direct-dofs
             A,B`` compares two settings of ``local_solve.DIRECT_DOFS`` instead (local
             solves on in both; the ``off_`` columns are A, the ``on_`` ones B).

Plain descent needs thousands of iterations; ``--gd-max-iter`` caps it, and a capped run
is reported as a lower bound of its time (``>``).  Every method solves the same problem:
``h`` fixed from the mesh depth as in the paper (``--fit-h`` fits it jointly instead, the
library's default, which plain descent handles badly).

Usage: ``python scripts/benchmark.py {paper,solver,slim,scale,kernels,profile,firstcall,families}
[options]``
(``--json PATH`` writes the rows; ``--device cuda`` solves on a GPU).
"""
from __future__ import annotations

import argparse
import json
import os
import resource
import sys
import time

import numpy as np
import torch

import torch_flatten as tf
from torch_flatten.phantoms import curved_slab_mesh, make_phantom, phantom_mesh

# (spacing mm, layers) giving about this many tets on the full-size phantoms.
SIZES = {"3k": (9.0, 2), "6.5k": (6.0, 2), "25k": (4.0, 3), "250k": (1.6, 5), "1M": (1.0, 8)}
SHAPES = ("bowl", "wrap", "fold", "saddle", "tube")
METHODS = ("gd", "preconditioned", "lbfgs", "newton")


def phantom(shape, size, seed=1):
    """(verts, tets, truth) of a benchmark phantom.  ``tube``: a constant-thickness slab
    wrapped ~290 degrees around a cylinder (the hardest unbending)."""
    spacing, layers = SIZES[size]
    if shape == "tube":
        return curved_slab_mesh(semi_axes=(95.0, 45.0), half_thickness=8.0,
                                spacing=spacing, layers=layers, shape="wrap", radius=37.0)
    return phantom_mesh(make_phantom(shape, seed=seed), spacing=spacing, layers=layers)


FIT_H = False   # set by --fit-h; the paper (and its plain descent) keeps h fixed


def solve_row(verts, tets, method, voxel=3.0, max_iter=None, device=None, **kw):
    t0 = time.perf_counter()
    r = tf.flatten_mesh(verts, tets, voxel_size=voxel, method=method, max_iter=max_iter,
                        device=device, fit_h=FIT_H, **kw)
    sec = time.perf_counter() - t0
    m = r.metrics
    return {"method": method, "tets": int(len(r.tets)), "iterations": r.iterations,
            "converged": r.converged, "seconds": sec, "solve_seconds": m["seconds"]["solve"],
            "energy": m["energy"], "grad_norm": r.grad_norm,
            "td_median": m["template_distance_vox"]["median"],
            "td_max": m["template_distance_vox"]["max"],
            "distortion_above_min": m["distortion_above_min"], "flipped": m["flipped_tets"]}


def fmt_table(rows, cols):
    out = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    for r in rows:
        cells = []
        for c in cols:
            v = r.get(c, "")
            cells.append(f"{v:.4g}" if isinstance(v, float) else str(v))
        out.append("| " + " | ".join(cells) + " |")
    return "\n".join(out)


def cmd_paper(args):
    rows = []
    for size in args.sizes.split(","):
        v, t, _ = phantom("bowl", size, seed=args.seed)
        for method in args.methods.split(","):
            cap = args.gd_max_iter if method == "gd" else None
            row = solve_row(v, t, method, max_iter=cap, device=args.device)
            row["size"] = size
            rows.append(row)
            print(f"  {size} {method}: {row['iterations']} it, {row['seconds']:.2f} s", file=sys.stderr)
    _ratios(rows, key="size")
    print(fmt_table(rows, ["size", "tets", "method", "iterations", "converged", "seconds",
                           "speedup_vs_gd", "energy", "td_median", "td_max",
                           "distortion_above_min", "flipped"]))
    return rows


def _ratios(rows, key):
    for r in rows:
        base = [b for b in rows if b[key] == r[key] and b.get("shape") == r.get("shape")
                and b["method"] == "gd"]
        if base:
            s = base[0]["seconds"] / r["seconds"]
            r["speedup_vs_gd"] = (">" if not base[0]["converged"] else "") + f"{s:.1f}x"


def cmd_solver(args):
    rows = []
    for size in args.sizes.split(","):
        for shape in args.shapes.split(","):
            v, t, _ = phantom(shape, size, seed=args.seed)
            for method in args.methods.split(","):
                if method == "gd" and size not in args.gd_sizes.split(","):
                    continue
                cap = args.gd_max_iter if method == "gd" else None
                row = solve_row(v, t, method, max_iter=cap, device=args.device)
                row.update(size=size, shape=shape)
                rows.append(row)
                print(f"  {size} {shape} {method}: {row['iterations']} it, "
                      f"{row['seconds']:.2f} s", file=sys.stderr, flush=True)
    for r in rows:
        base = [b for b in rows if b["size"] == r["size"] and b["shape"] == r["shape"]
                and b["method"] == "gd"]
        if base:
            s = base[0]["seconds"] / r["seconds"]
            r["speedup_vs_gd"] = (">" if not base[0]["converged"] else "") + f"{s:.1f}x"
    print(fmt_table(rows, ["size", "shape", "tets", "method", "iterations", "converged",
                           "seconds", "speedup_vs_gd", "energy", "td_median",
                           "distortion_above_min", "flipped"]))
    return rows


def twisted_start(verts):
    """Twist 90 degrees about the long principal axis and compress it to 70%."""
    c = verts - verts.mean(0)
    _, _, vt = np.linalg.svd(c, full_matrices=False)
    q = c @ vt.T                                        # principal frame, x longest
    s = (q[:, 0] - q[:, 0].min()) / np.ptp(q[:, 0])
    ang = s * np.pi / 2
    out = np.stack([0.7 * q[:, 0], np.cos(ang) * q[:, 1] - np.sin(ang) * q[:, 2],
                    np.sin(ang) * q[:, 1] + np.cos(ang) * q[:, 2]], 1)
    return out


def sd_energy_np(rest, x, tets):
    from torch_flatten.metrics import tet_jacobians
    j = tet_jacobians(rest, x, tets)
    det = np.linalg.det(j)
    if (det <= 0).any():
        return np.inf
    e = rest[tets[:, 1:]] - rest[tets[:, :1]]
    vol = np.abs(np.linalg.det(e))
    d = (j ** 2).sum((1, 2)) + (np.linalg.inv(j) ** 2).sum((1, 2))
    return float((vol * d).sum() / vol.sum())


def _busy_processes(n):
    """``n`` CPU-bound child processes (a busy machine); the caller terminates them.  A
    SIGTERM then exits through the caller's ``finally`` rather than orphaning them."""
    import signal
    import subprocess
    if n:
        signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))
    return [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(n)]


def cmd_slim(args):
    import igl
    rows = []
    busy = _busy_processes(args.load)
    try:
        for size in args.sizes.split(","):
            rows += _slim_rows(igl, size, args)
    finally:
        for proc in busy:
            proc.terminate()
        for proc in busy:
            proc.wait()
    for r in rows:
        slim = [s for s in rows if s["size"] == r["size"] and s["solver"] == "libigl SLIM"]
        if slim:
            r["speedup_vs_slim"] = f"{slim[0]['seconds'] / r['seconds']:.1f}x"
            r["cpu_speedup_vs_slim"] = f"{slim[0]['cpu_seconds'] / r['cpu_seconds']:.1f}x"
    print(f"threads {torch.get_num_threads()}, busy processes {args.load}, "
          f"load average {os.getloadavg()[0]:.1f}")
    print(fmt_table(rows, ["size", "tets", "solver", "iterations", "runs", "seconds", "cpu_seconds",
                           "speedup_vs_slim", "cpu_speedup_vs_slim", "E0-6", "E-6", "reached"]))
    return rows


def _relax_profile(start, tets, rest, target, method, args):
    """Where one ``relax`` spends its CPU time (``cProfile`` with a CPU timer), in
    milliseconds: the set-up phases per solve, the solver phases per iteration, and one
    fused energy-and-gradient evaluation of the same mesh (``eval_ms``) as the unit.
    Function names that exist in earlier trees too, so another checkout can be profiled."""
    import cProfile
    import pstats
    from torch_flatten.energy import FlattenEnergy
    part = {"rest": rest, "tets": tets, "tet_weight": tf.TetMesh(rest, tets).normalized_volumes(),
            "target": np.zeros(len(rest)), "vert_weight": np.zeros(len(rest))}
    unit = _eval_unit(FlattenEnergy.concatenate([part], device=args.device), n=20)["fused"]
    prof = cProfile.Profile(time.process_time)
    prof.enable()
    r = tf.relax(start, tets, rest, target_energy=target, tol=0.0, method=method,
                 max_iter=args.max_iter, device=args.device)
    prof.disable()
    st = pstats.Stats(prof).stats
    its = max(r.iterations, 1)
    cum = lambda *spec: _cum(st, *spec)[0]  # noqa: E731
    total, steps = cum("relax", "flatten"), cum("step", "optim")
    setup = {"setup_mesh_checks_ms": cum("__post_init__", "mesh") + cum("count_flipped", "metrics"),
             "setup_energy_ms": cum("concatenate", "energy"),
             "setup_laplacian_ms": cum("rest_laplacian", "energy"),
             "setup_factorisation_ms": cum("splu")}
    setup["setup_other_and_final_ms"] = total - steps - sum(setup.values())
    out = {"iterations": r.iterations, "eval_ms": 1e3 * unit, "total_ms": 1e3 * total}
    out.update({k: 1e3 * v for k, v in setup.items()})
    sec, calls = _cum(st, "energy_and_grad")
    grads = sec * (calls - 1) / max(calls, 1)          # the last one is at the returned point
    line = cum("_evaluate", "optim") - grads
    bound = max(cum("flip_free_step_min", "ops"), cum("flip_free_step", "ops"))
    solves = cum("apply_inverse", "optim")
    direction = cum("__call__", "optim")
    per_it = {"it_energy_grad_ms": grads, "it_line_search_ms": line, "it_bound_ms": bound,
              "it_preconditioner_ms": solves, "it_direction_other_ms": direction - solves,
              "it_python_other_ms": steps - grads - line - bound - direction}
    out.update({k: 1e3 * v / its for k, v in per_it.items()})
    out["it_total_ms"] = 1e3 * steps / its
    return out


def _slim_rows(igl, size, args):
    """``relax`` and SLIM from the same twisted start to the same energy, in wall and
    process CPU seconds.  SLIM runs once, timed on its own calls only; each ``relax``
    method runs ``args.repeat`` times, spread over SLIM's run (one run every
    ``args.interleave`` SLIM iterations, the rest after it), so that both see the same
    machine, and counts with its median."""
    v, t, _ = phantom("bowl", size, seed=args.seed)
    mesh = tf.TetMesh(v, t)
    rest, tets = mesh.verts, mesh.tets
    start = twisted_start(rest)
    # The twist of the principal frame may be a reflection: keep tets positive.
    if np.linalg.det(np.linalg.svd(rest - rest.mean(0))[2]) < 0:
        start[:, 2] *= -1
    e0 = sd_energy_np(rest, start, tets)
    target = 6.0 + args.target
    methods = args.methods.split(",")
    runs = {m: [] for m in methods}

    def ours():
        for method in methods:
            t0, c0 = time.perf_counter(), time.process_time()
            r = tf.relax(start, tets, rest, target_energy=target, tol=0.0, method=method,
                         max_iter=args.max_iter, device=args.device)
            runs[method].append((time.perf_counter() - t0, time.process_time() - c0, r))

    ours()
    # SLIM: time only its own calls; our energy evaluation is excluded.
    t0, c0 = time.perf_counter(), time.process_time()
    data = igl.slim_precompute(np.asfortranarray(rest), np.asfortranarray(tets.astype(np.int32)),
                               np.asfortranarray(start), igl.MappingEnergyType.SYMMETRIC_DIRICHLET,
                               np.zeros(0, np.int32), np.zeros((0, 3)), 0.0)
    spent, spent_cpu = time.perf_counter() - t0, time.process_time() - c0
    it, e = 0, e0
    while it < args.max_iter and e > target:
        t0, c0 = time.perf_counter(), time.process_time()
        x = igl.slim_solve(data, 1)
        spent += time.perf_counter() - t0
        spent_cpu += time.process_time() - c0
        it += 1
        e = sd_energy_np(rest, np.asarray(x), tets)
        if it % args.interleave == 0 and len(runs[methods[0]]) < args.repeat:
            ours()
    while len(runs[methods[0]]) < args.repeat:
        ours()
    rows = []
    for method in methods:
        wall, cpu, r = zip(*runs[method])
        r = r[-1]
        rows.append({"size": size, "tets": len(tets), "solver": f"torch_flatten:{method}",
                     "iterations": r.iterations, "seconds": float(np.median(wall)),
                     "cpu_seconds": float(np.median(cpu)), "runs": len(wall),
                     "E-6": r.energy - 6.0, "reached": r.energy <= target, "E0-6": e0 - 6})
        print(f"  {size} {method}: {r.iterations} it, median {rows[-1]['seconds']:.3f} s "
              f"({rows[-1]['cpu_seconds']:.3f} s CPU) of {len(wall)} runs", file=sys.stderr)
        if args.profile:
            prof = _relax_profile(start, tets, rest, target, method, args)
            rows[-1]["profile"] = prof
            print("  profile " + json.dumps({k: round(x, 3) for k, x in prof.items()}),
                  file=sys.stderr, flush=True)
    rows.append({"size": size, "tets": len(tets), "solver": "libigl SLIM", "iterations": it,
                 "seconds": spent, "cpu_seconds": spent_cpu, "runs": 1, "E-6": e - 6.0,
                 "reached": e <= target, "E0-6": e0 - 6})
    print(f"  {size} SLIM: {it} it {spent:.2f} s ({spent_cpu:.2f} s CPU)", file=sys.stderr)
    return rows


def _solver_kw(args):
    """Solver options beyond ``method`` that were asked for (none by default, so that
    ``PYTHONPATH=<older checkout>`` runs against a tree that lacks them)."""
    pc = getattr(args, "preconditioner", None)
    return {} if pc in (None, "auto") else {"preconditioner": pc}


def cmd_scale(args):
    c0 = time.process_time()
    v, t, _ = phantom(args.shape, args.size, seed=args.seed)
    mesh_cpu = time.process_time() - c0
    rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    c0 = time.process_time()
    row = solve_row(v, t, args.method, device=args.device, **_solver_kw(args))
    cpu = time.process_time() - c0
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    row.update(size=args.size, shape=args.shape, peak_rss_mib=rss, rss_before_mib=rss0,
               cpu_seconds=cpu, mesh_cpu_seconds=mesh_cpu,
               preconditioner=getattr(args, "preconditioner", None) or "auto")
    if args.device and str(args.device).startswith("cuda"):
        row["peak_cuda_mib"] = torch.cuda.max_memory_allocated() / 2 ** 20
    print(fmt_table([row], [c for c in ["size", "shape", "tets", "method", "preconditioner",
                                        "iterations", "converged", "seconds", "solve_seconds",
                                        "cpu_seconds", "mesh_cpu_seconds", "td_median",
                                        "distortion_above_min", "flipped", "rss_before_mib",
                                        "peak_rss_mib", "peak_cuda_mib"] if c in row]))
    return [row]


def _cum(stats, name, file_part=""):
    """Cumulative seconds and calls of the functions called ``name`` in a pstats dict."""
    sec = calls = 0
    for (fn, _, func), (cc, nc, tt, ct, _) in stats.items():
        if func == name and file_part in fn:
            sec += ct
            calls += nc
    return sec, calls


def _eval_unit(energy, n=20):
    """CPU seconds of one energy-and-gradient evaluation (the least of ``n``): autograd
    (``energy(x)``, ``backward``) and, where the tree has it, the fused
    ``energy_and_grad``."""
    x = energy.rest.clone().requires_grad_(True)

    def autograd():
        x.grad = None
        energy(x).sum().backward()

    out = {}
    fns = {"autograd": autograd}
    if hasattr(energy, "energy_and_grad"):
        fns["fused"] = lambda: energy.energy_and_grad(x.detach())
    for name, fn in fns.items():
        fn()
        ts = []
        for _ in range(n):
            t0 = time.process_time()
            fn()
            ts.append(time.process_time() - t0)
        out[name] = float(np.min(ts))
    return out


def cmd_profile(args):
    import cProfile
    import pstats
    global FIT_H
    FIT_H = True if args.fit_h else None         # the library default (h fitted)
    rows = []
    for size in args.sizes.split(","):
        v, t, _ = phantom(args.shape, size, seed=args.seed)
        captured, restore = _captured_solves()
        try:
            kw = _solver_kw(args)
            solve_row(v, t, args.method, max_iter=2, **kw)      # warm this mesh's paths
            best = None
            for _ in range(args.repeat):                        # unprofiled: the ratio
                row = solve_row(v, t, args.method, **kw)
                row["solve_seconds"] = captured["cpu"]
                unit = _eval_unit(captured["energy"])
                r = row["solve_seconds"] / unit["autograd"]
                if best is None or r < best[0]:
                    best = (r, row, unit)
            _, row, unit = best
            prof = cProfile.Profile(time.process_time)
            prof.enable()
            prow = solve_row(v, t, args.method, **kw)
            prof.disable()
            prow["solve_seconds"] = captured["cpu"]
        finally:
            restore()
        st = pstats.Stats(prof).stats
        opt = captured["opt"]
        its = max(prow["iterations"], 1)
        cg = list(getattr(opt.direction, "cg_iterations", []))
        ph = {k: _cum(st, *spec)[0] for k, spec in {
            "eigensystem": ("_eigensystem", "optim"),
            "cg_hessian_vector": ("hessian_vector", "optim"),
            "preconditioner_solves": ("apply_inverse",),
            "compiled_cg": ("_cg_compiled", "optim"),           # products and solves in C++
            "factorisation": ("splu",),                        # LU only (older trees)
            "preconditioner_setup": ("make_preconditioner",),
            "bound": ("flip_free_step", "ops"),               # batches (and older trees)
            "bound_least": ("flip_free_step_min", "ops"),     # one mesh; holds the above
            "evaluations": ("_evaluate",),
            "direction": ("__call__", "optim"),
            "steps": ("step", "optim"),
        }.items()}
        # The least step's reference calls the per-tet op: the larger is the bound.
        ph["bound"] = max(ph["bound"], ph.pop("bound_least"))
        # The set-up of the preconditioner, LU or AMG; older trees only have splu.
        ph["factorisation"] = max(ph["factorisation"], ph.pop("preconditioner_setup"))
        ph["cg_other"] = ph["direction"] - ph["eigensystem"] - ph["cg_hessian_vector"] \
            - ph["preconditioner_solves"] - ph["compiled_cg"]
        ph["python_other"] = ph["steps"] - ph["direction"] - ph["bound"] - ph["evaluations"]
        ph["setup_and_final"] = prow["solve_seconds"] - ph["steps"]
        out = {"size": size, "tets": row["tets"],
               "preconditioner": getattr(getattr(opt.direction, "preconditioner", None), "name",
                                         "lu"),
               "iterations": row["iterations"],
               "converged": row["converged"], "solve_s": row["solve_seconds"],
               "eval_autograd_ms": 1e3 * unit["autograd"],
               "solve_over_eval_autograd": row["solve_seconds"] / unit["autograd"]}
        if "fused" in unit:
            out["eval_fused_ms"] = 1e3 * unit["fused"]
            out["solve_over_eval_fused"] = row["solve_seconds"] / unit["fused"]
        out["cg_iterations"] = cg
        out["profiled_solve_s"] = prow["solve_seconds"]
        for k, sec in ph.items():
            if k in ("factorisation", "setup_and_final"):
                out[f"{k}_evals"] = sec / unit["autograd"]
            else:
                out[f"{k}_evals_per_it"] = sec / its / unit["autograd"]
        rows.append(out)
        print("  " + json.dumps({k: (round(x, 3) if isinstance(x, float) else x)
                                  for k, x in out.items()}), file=sys.stderr, flush=True)
    cols = list(rows[0])
    print(fmt_table(rows, [c for c in cols if c != "cg_iterations"]))
    print("CG iterations per Newton step: " + "; ".join(f"{r['size']}: {r['cg_iterations']}" for r in rows))
    return rows


def _captured_solves():
    """Patch the solver's entry point to record each solve's energy, CPU seconds and
    optimizer in the returned dict; ``restore()`` undoes it."""
    from torch_flatten import flatten as fl
    captured, run = {}, fl._run

    def spy(energy, x0, **kw):
        t0 = time.process_time()
        out = run(energy, x0, **kw)
        captured.update(energy=energy, cpu=time.process_time() - t0, opt=out[1])
        return out

    def restore():
        fl._run = run

    fl._run = spy
    return captured, restore


def cmd_families(args):
    import tempfile
    import warnings

    from torch_flatten import phantoms as P
    from torch_flatten.pipeline import prepare_subject
    families = P.FAMILIES if args.families == "all" else tuple(args.families.split(","))
    unknown = sorted(set(families) - set(P.FAMILIES))
    if unknown:
        raise SystemExit(f"benchmark.py families: unknown families {unknown}; "
                         f"choose from {list(P.FAMILIES)}")
    if args.seeds < 1 or args.repeat < 1:
        raise SystemExit(f"benchmark.py families: --seeds and --repeat must be >= 1, got "
                         f"{args.seeds} and {args.repeat}")
    from torch_flatten import local_solve as L
    direct, default_direct = None, L.DIRECT_DOFS
    if args.direct_dofs is not None:
        try:
            direct = [int(a) for a in args.direct_dofs.split(",")]
        except ValueError:
            direct = []
        if len(direct) != 2 or min(direct) < 0:
            raise SystemExit(f"benchmark.py families: --direct-dofs takes two integers >= 0 "
                             f"(A,B), got {args.direct_dofs!r}")
    rows = []
    captured, restore = _captured_solves()
    try:
        with tempfile.TemporaryDirectory() as tmp:
            for fam in families:
                for seed in range(args.first_seed, args.first_seed + args.seeds):
                    files = P.write_phantom(P.make_family(fam, seed), tmp, f"{fam}_{seed}",
                                            surroundings=True)
                    with warnings.catch_warnings():
                        warnings.simplefilter("ignore")
                        prep = prepare_subject(files["seg"], files["image"],
                                               target_tets=args.tets)
                    inp = prep.solver_input()        # what flatten_subject solves
                    best = {}
                    for _ in range(args.repeat):
                        for local in (False, True):
                            if direct is not None:
                                L.DIRECT_DOFS = direct[local]
                            r = tf.flatten_mesh(**inp, device=args.device,
                                                local_solve=local or direct is not None)
                            cpu = captured["cpu"]
                            if local not in best or cpu < best[local][0]:
                                cg = getattr(captured["opt"].direction, "cg_iterations", [])
                                best[local] = (cpu, r, int(sum(cg)))
                    unit = _eval_unit(captured["energy"])["autograd"]
                    (c0, r0, cg0), (c1, r1, cg1) = best[False], best[True]
                    row = {"family": fam, "seed": seed, "tets": int(len(r1.tets)),
                           "eval_ms": 1e3 * unit,
                           "off_iterations": r0.iterations, "off_cg": cg0,
                           "off_evals": c0 / unit,
                           "on_iterations": r1.iterations,
                           "on_local_iterations": r1.metrics["local_iterations"],
                           "on_cg": cg1, "on_evals": c1 / unit, "speedup": c0 / c1,
                           "energy_on_minus_off": r1.metrics["energy"] - r0.metrics["energy"],
                           "converged": bool(r0.converged and r1.converged),
                           "flipped": r0.metrics["flipped_tets"] + r1.metrics["flipped_tets"]}
                    rows.append(row)
                    print("  " + json.dumps({k: (round(x, 3) if isinstance(x, float) else x)
                                             for k, x in row.items()}),
                          file=sys.stderr, flush=True)
    finally:
        restore()
        L.DIRECT_DOFS = default_direct
    print(fmt_table(rows, list(rows[0])))
    return rows


_FIRST_CALL = """
import sys, time
t0 = time.perf_counter()
import torch, torch_flatten as tf
from torch_flatten import ops
imp = time.perf_counter() - t0
if sys.argv[1] == "torch":
    ops._check = torch._check
    for op in ops._CUSTOM_OPS:
        for f in op._backend_fns.values():
            if hasattr(f.__wrapped__, "__dynamo_disable"):
                delattr(f.__wrapped__, "__dynamo_disable")
from torch_flatten.phantoms import curved_slab_mesh
v, t, _ = curved_slab_mesh(shape="bowl", radius=60.0)
c = [time.process_time()]
for _ in range(2):
    tf.flatten_mesh(v, t, voxel_size=2.0)
    c.append(time.process_time())
print(imp, c[1] - c[0], c[2] - c[1])
"""


def cmd_firstcall(args):
    import statistics
    import subprocess
    env = dict(os.environ, OMP_NUM_THREADS=str(args.threads or 1))
    got = {"shipped": [], "torch": []}
    for i in range(args.repeat):
        for mode in (("shipped", "torch") if i % 2 == 0 else ("torch", "shipped")):
            out = subprocess.run([sys.executable, "-c", _FIRST_CALL, mode], env=env,
                                 capture_output=True, text=True, check=True)
            got[mode].append([float(x) for x in out.stdout.split()])
    rows = []
    for mode, runs in got.items():
        imp, first, second = (statistics.median(r[k] for r in runs) for k in range(3))
        rows.append({"ops": mode, "runs": len(runs), "import_s": round(imp, 2),
                     "first_solve_cpu_s": round(first, 2), "second_solve_cpu_s": round(second, 2),
                     "first_call_overhead_s": round(statistics.median(r[1] - r[2] for r in runs), 2)})
    print(fmt_table(rows, list(rows[0])))
    return rows


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    sub = p.add_subparsers(dest="cmd", required=True)
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("--device", default=None)
    common.add_argument("--seed", type=int, default=1)
    common.add_argument("--json", default=None)
    common.add_argument("--threads", type=int, default=None)
    common.add_argument("--fit-h", action="store_true",
                        help="fit h jointly (the library default); off: h fixed from the "
                             "mesh depth, the paper's problem, for every method alike")
    a = sub.add_parser("paper", parents=[common])
    a.add_argument("--sizes", default="6.5k,25k")
    a.add_argument("--methods", default="gd,preconditioned,newton")
    a.add_argument("--gd-max-iter", type=int, default=10000)
    b = sub.add_parser("solver", parents=[common])
    b.add_argument("--sizes", default="3k,25k")
    b.add_argument("--shapes", default=",".join(SHAPES))
    b.add_argument("--methods", default=",".join(METHODS))
    b.add_argument("--gd-sizes", default="3k", help="sizes at which plain descent runs")
    b.add_argument("--gd-max-iter", type=int, default=10000)
    c = sub.add_parser("slim", parents=[common])
    c.add_argument("--sizes", default="25k")
    c.add_argument("--methods", default="newton,lbfgs")
    c.add_argument("--target", type=float, default=1e-3, help="stop at E - 6 below this")
    c.add_argument("--max-iter", type=int, default=500)
    c.add_argument("--repeat", type=int, default=7, help="relax runs per method (median)")
    c.add_argument("--interleave", type=int, default=10,
                   help="one relax run per method every this many SLIM iterations")
    c.add_argument("--profile", action="store_true",
                   help="one more relax per method under cProfile: set-up and per-iteration phases")
    c.add_argument("--load", type=int, default=0,
                   help="CPU-bound processes to run alongside (a busy machine)")
    d = sub.add_parser("scale", parents=[common])
    d.add_argument("--size", default="1M", choices=sorted(SIZES))
    d.add_argument("--shape", default="bowl")
    d.add_argument("--method", default="newton")
    d.add_argument("--preconditioner", default="auto", choices=("auto", "lu", "amg"))
    e = sub.add_parser("profile", parents=[common])
    e.add_argument("--sizes", default="3k,25k")
    e.add_argument("--shape", default="bowl")
    e.add_argument("--method", default="newton")
    e.add_argument("--preconditioner", default="auto", choices=("auto", "lu", "amg"))
    e.add_argument("--repeat", type=int, default=3, help="unprofiled solves; the fastest counts")
    f = sub.add_parser("firstcall", parents=[common])
    f.add_argument("--repeat", type=int, default=4, help="fresh processes per mode")
    g = sub.add_parser("families", parents=[common])
    g.add_argument("--families", default="all", help="comma-separated, or all")
    g.add_argument("--seeds", type=int, default=1)
    g.add_argument("--first-seed", type=int, default=0)
    g.add_argument("--tets", type=int, default=6500, help="the pipeline's target_tets")
    g.add_argument("--repeat", type=int, default=2, help="solves per mode; the fastest counts")
    g.add_argument("--direct-dofs", default=None,
                   help="A,B: compare local_solve.DIRECT_DOFS = A (off_ columns) and B (on_), "
                        "local solves on in both, instead of local solves off and on")
    sub.add_parser("kernels", add_help=False)
    args, rest = p.parse_known_args(argv)
    if args.cmd == "kernels":
        import bench_kernels            # beside this script (sys.path[0])
        return bench_kernels.main(rest)
    if rest:
        p.error(f"unrecognised arguments: {' '.join(rest)}")
    # Comma lists of named phantoms: a wrong name is an argument error, not a KeyError
    # after the warm-up.
    for opt, known in (("sizes", SIZES), ("gd_sizes", SIZES), ("shapes", SHAPES),
                       ("shape", SHAPES), ("methods", METHODS), ("method", METHODS)):
        value = getattr(args, opt, None)
        unknown = [x for x in (value.split(",") if value else []) if x not in known]
        if unknown:
            p.error(f"--{opt.replace('_', '-')}: unknown {', '.join(unknown)}; choose from "
                    f"{', '.join(known)}")
    if args.cmd == "firstcall":
        rows = cmd_firstcall(args)
        if args.json:
            with open(args.json, "w") as fh:
                json.dump(rows, fh, indent=1)
        return 0
    if args.threads:
        torch.set_num_threads(args.threads)
    global FIT_H
    FIT_H = bool(getattr(args, "fit_h", False))
    print(f"torch_flatten backend: {tf.backend(args.device or 'cpu')}, torch threads: "
          f"{torch.get_num_threads()}", file=sys.stderr)
    # Warm-up: first calls pay for lazy initialisation (linalg, the extension, scipy).
    wv, wt, _ = curved_slab_mesh(semi_axes=(20.0, 15.0), half_thickness=5.0, spacing=5.0, layers=2)
    for m in METHODS:
        tf.flatten_mesh(wv, wt, method=m, max_iter=3, device=args.device)
    rows = {"paper": cmd_paper, "solver": cmd_solver, "slim": cmd_slim, "scale": cmd_scale,
            "profile": cmd_profile, "families": cmd_families}[args.cmd](args)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(rows, f, indent=1, default=str)
    return 0


if __name__ == "__main__":
    sys.exit(main())
