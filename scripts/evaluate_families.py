#!/usr/bin/env python
"""The whole pipeline (NIfTI in) on every phantom family over several seeds, with truth.

    python scripts/evaluate_families.py [--seeds 5] [--first-seed 0] [--families spur ...]
                                        [--out families_out] [--mesher lattice]
                                        [--dtype float64|float32] [--tets 6500]

Each subject is written by :func:`torch_flatten.phantoms.write_phantom` (images with
amniotic fluid and the uterine wall around the organ) and flattened by
:func:`torch_flatten.pipeline.flatten_subject` with the defaults.  Per family it prints
the side accuracy against the phantom's truth (boundary vertices labelled fetal or
maternal whose true side is fetal or maternal; artefacts and cut faces left out), the rim
share of the boundary area, distortion above the minimum, the template distance, the
QC status, the mesh quality, the solver's outcome (iterations, converged, final |g|,
energy, flipped tets) and the seconds per stage; every subject's row goes to
``OUT/families.json``.  ``--dtype float32`` solves in single precision (the rest of the
pipeline is unchanged); :func:`torch_flatten.evaluation.compare_precisions` puts two such
runs side by side (``--compare A/families.json B/families.json``).
"""
import argparse
import json
import os
import sys
import time
import warnings

import numpy as np


def run_one(family, seed, out, mesher, dtype="float64", target_tets=6500):
    import torch
    from torch_flatten import phantoms as P
    from torch_flatten.evaluation import boundary_side_accuracy
    from torch_flatten.pipeline import flatten_subject
    ph = P.make_family(family, seed)
    sid = f"{family}_{seed}"
    files = P.write_phantom(ph, os.path.join(out, "in"), sid, surroundings=True)
    t0 = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        r = flatten_subject(files["seg"], files["image"], os.path.join(out, sid),
                            force=True, mesher=mesher, target_tets=target_tets,
                            solver_options={"dtype": getattr(torch, dtype)})
    wall = time.perf_counter() - t0
    m, res = r["metrics"], r["result"]
    acc, n = boundary_side_accuracy(ph, ph.rasterize(), res.rest_verts, res.tets, res.labels)
    s = m["seconds"]
    return {"family": family, "seed": seed, "status": m["status"],
            "reasons": m["qc"]["reasons"], "side_accuracy": acc, "scored_vertices": n,
            "rim_share": m["sides"].get("rim_share"), "margin": m["sides"].get("margin"),
            "image_agrees": (m["sides"].get("image_evidence") or {}).get("agrees"),
            "distortion_above_min": m["distortion_above_min"],
            "template_distance_median_vox": m["template_distance_vox"]["median"],
            "template_distance_p95_vox": m["template_distance_vox"]["p95"],
            "iterations": m["iterations"], "converged": m["converged"],
            "stop_reason": m["stop_reason"], "grad_norm": m["grad_norm"],
            "energy": m["energy"], "flipped_tets": m["flipped_tets"],
            "dtype": m.get("dtype", dtype), "h_mm": m["h_mm"], "n_tets": m["n_tets"],
            "min_dihedral_deg": m["mesh"].get("min_dihedral_deg"),
            "min_radius_ratio": m["mesh"].get("min_radius_ratio"),
            "seconds": {k: s[k] for k in ("mesh", "labels", "solve", "resample", "write",
                                          "total")}, "wall_seconds": wall,
            # Per iteration, to tell a stalled line search from slow progress.
            "grad_history": [float(h["grad_norm"]) for h in res.history],
            "step_history": [float(h["step"]) for h in res.history]}


def table(rows):
    fams = list(dict.fromkeys(r["family"] for r in rows))
    head = ("| family | seeds | ok / suspect | side accuracy min / median | rim share median "
            "| distortion median / max | template dist. median (vox) | iterations max "
            "| min dihedral (deg) | mesh s | solve s | total s |")
    lines = [head, "|" + "---|" * 12]
    for f in fams:
        rs = [r for r in rows if r["family"] == f]

        def med(k):
            return float(np.nanmedian([r[k] for r in rs]))
        acc = [r["side_accuracy"] for r in rs]
        ok = sum(r["status"] == "ok" for r in rs)
        lines.append(
            f"| {f} | {len(rs)} | {ok} / {len(rs) - ok} | {np.nanmin(acc):.3f} / "
            f"{np.nanmedian(acc):.3f} | {med('rim_share'):.2f} | "
            f"{med('distortion_above_min'):.4f} / "
            f"{max(r['distortion_above_min'] for r in rs):.4f} | "
            f"{med('template_distance_median_vox'):.3f} | {max(r['iterations'] for r in rs)} | "
            f"{min(r['min_dihedral_deg'] for r in rs):.1f} | "
            f"{np.median([r['seconds']['mesh'] for r in rs]):.1f} | "
            f"{np.median([r['seconds']['solve'] for r in rs]):.1f} | "
            f"{np.median([r['seconds']['total'] for r in rs]):.1f} |")
    return "\n".join(lines)


def main(argv=None):
    from torch_flatten.phantoms import FAMILIES
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seeds", type=int, default=5)
    p.add_argument("--first-seed", type=int, default=0, help="seeds first-seed, first-seed+1, ...")
    p.add_argument("--families", nargs="*", default=list(FAMILIES), choices=FAMILIES)
    p.add_argument("--out", default="families_out")
    p.add_argument("--mesher", default="lattice", choices=("lattice", "ftetwild"))
    p.add_argument("--dtype", default="float64", choices=("float64", "float32"),
                   help="solver precision (default float64)")
    p.add_argument("--tets", type=int, default=6500,
                   help="target tets per subject (default 6500, the pipeline's)")
    p.add_argument("--compare", nargs=2, metavar=("A", "B"), default=None,
                   help="print the per-subject comparison of two families.json files, or "
                        "of two --out folders holding one (e.g. float64 and float32 runs), "
                        "and exit")
    a = p.parse_args(argv)
    if a.compare:
        from torch_flatten.evaluation import compare_precisions, format_comparison
        rows = []
        for f in a.compare:
            path = os.path.join(f, "families.json") if os.path.isdir(f) else f
            try:
                with open(path) as fh:
                    rows.append(json.load(fh))
            except (OSError, ValueError) as exc:
                p.error(f"--compare: cannot read {path}: {exc}")
        print(format_comparison(compare_precisions(*rows)))
        return 0
    rows = []
    for f in a.families:
        for seed in range(a.first_seed, a.first_seed + a.seeds):
            try:
                row = run_one(f, seed, a.out, a.mesher, a.dtype, a.tets)
            except Exception as exc:       # a refused or failed subject is a result too
                row = {"family": f, "seed": seed, "status": "failed", "dtype": a.dtype,
                       "reasons": [f"{type(exc).__name__}: {exc}"]}
            rows.append(row)
            print(f"{f} seed {seed}: {row['status']}"
                  + (f" accuracy {row['side_accuracy']:.3f}" if "side_accuracy" in row else "")
                  + (f", {row['iterations']} iterations, |g| {row['grad_norm']:.2e}"
                     + ("" if row["converged"] else " NOT converged")
                     if "iterations" in row else "")
                  + (f" ({'; '.join(row['reasons'])})" if row["reasons"] else ""),
                  file=sys.stderr, flush=True)
    os.makedirs(a.out, exist_ok=True)
    with open(os.path.join(a.out, "families.json"), "w") as fh:
        json.dump(rows, fh, indent=1, default=float)
    print(table([r for r in rows if r["status"] != "failed"]))
    failed = [r for r in rows if r["status"] == "failed"]
    for r in failed:
        print(f"failed: {r['family']} seed {r['seed']}: {r['reasons'][0]}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
