#!/usr/bin/env python
"""Measure the quality-control checks (torch_flatten.qc) on good and broken flattenings.

Good runs: phantom meshes (:func:`torch_flatten.phantoms.phantom_mesh`) of every shape
family and several seeds, and the original slab phantoms (``curved_slab_mesh``), each
flattened with its own side labels and fitted ``h``.  Broken runs, on the same meshes:

- ``upside_down_start``: the rigid start turned over (180 degrees about the template x
  axis), which is what an upside-down alignment hands the solver;
- ``h_far_high`` / ``h_far_low``: ``h`` fixed at 3x / 0.33x the mesh-depth estimate;
- ``rim_40`` / ``rim_80``: the automatic labels with the rim grown along the boundary to
  40 % / 80 % of its area (the bilobed failure: a rim that swallowed 83 % of the
  boundary vertices);
- ``spur_as_fetal``: the fetal side is a tiny patch (a vertex and its ring, i.e. a spur
  of the mask picked as one cluster), everything else maternal;
- ``not_converged``: ``max_iter=2``;
- ``swap_sides``: the labels turned over; reported apart, it is the same map rotated
  (no geometric check can or should fail it).

Prints, per check, the good runs' range and every broken case's range, and the
verdict of :func:`torch_flatten.qc.assess` on each run.  ``--json FILE`` also writes
every run's checks.

    python scripts/measure_qc.py                 # ~3 min on 1 core
    python scripts/measure_qc.py --seeds 2 --quick
"""
from __future__ import annotations

import argparse
import contextlib
import json
import time

import numpy as np

import torch  # noqa: E402

import torch_flatten.flatten as F  # noqa: E402
from torch_flatten import flatten_mesh, qc  # noqa: E402
from torch_flatten.mesh import TetMesh  # noqa: E402
from torch_flatten.phantoms import curved_slab_mesh, phantom_mesh  # noqa: E402
from torch_flatten.sides import boundary_adjacency, label_sides  # noqa: E402
from torch_flatten.template import FETAL, MATERNAL, RIM, half_height_from_mesh  # noqa: E402

VOXEL = 3.0
FAMILIES = ("bowl", "wrap", "fold", "saddle", "flat")
SLABS = ("bowl", "wrap", "fold", "saddle")
# (label, value getter) of the numbers printed per check.
CHECKS = [
    ("h_mm", lambda c: c["h_mm"]),
    ("h_ratio", lambda c: c["h_ratio"]),
    ("distortion_above_min", lambda c: c["distortion_above_min"]),
    ("template_dist_all_median_vox", lambda c: c["template_distance_all_vox"]["median"]),
    ("template_dist_all_p95_vox", lambda c: c["template_distance_all_vox"]["p95"]),
    ("template_dist_all_max_vox", lambda c: c["template_distance_all_vox"]["max"]),
    ("rim_outside_share", lambda c: c["rim_outside_share"]),
    ("rim_width_vox", lambda c: c["rim_width_vox"] if c["rim_width_vox"] is not None
     else float("nan")),
    ("rim_area_share", lambda c: c["rim_area_share"]),
    ("rim_vertex_share", lambda c: c["rim_vertex_share"]),
    ("min_side_area_share", lambda c: min(c["fetal_area_share"], c["maternal_area_share"])),
    ("iterations", lambda c: c["iterations"]),
    ("converged", lambda c: float(c["converged"])),
    ("flipped_tets", lambda c: c["flipped_tets"]),
]


@contextlib.contextmanager
def upside_down_start():
    """Make flatten_mesh start from its rigid alignment turned over about x."""
    orig = F.template_frame

    def turned(mesh, labels=None):
        center, rot = orig(mesh, labels)
        return center, rot * np.array([[1.0], [-1.0], [-1.0]])

    F.template_frame = turned
    try:
        yield
    finally:
        F.template_frame = orig


def auto_labels(verts, tets):
    """The labels flatten_mesh would compute itself (input vertex order)."""
    mesh = TetMesh(verts, tets)
    lab, _ = label_sides(mesh, rim_width=5.0 * VOXEL)
    out = np.zeros(len(verts), np.int64)
    out[mesh.vertex_map >= 0] = lab
    return out, mesh


def widen_rim(verts, tets, labels, target_share):
    """Grow the rim ring by ring along the boundary until it holds ``target_share`` of
    the boundary area."""
    mesh = TetMesh(verts, tets)
    faces = mesh.boundary_faces
    area = mesh.boundary_vertex_areas()
    adj = boundary_adjacency(faces, len(verts)).astype(bool)
    lab = labels.copy()
    bv = np.unique(faces)
    while area[lab == RIM].sum() < target_share * area[bv].sum():
        grow = (adj @ (lab == RIM)).astype(bool) & ((lab == FETAL) | (lab == MATERNAL))
        if not grow.any():
            break
        lab[grow] = RIM
    return lab


def spur_as_fetal(verts, tets, labels):
    """A 'spur' as the whole fetal side: one fetal vertex and its boundary ring stay
    fetal, the next ring becomes rim, the rest of the boundary maternal."""
    mesh = TetMesh(verts, tets)
    adj = boundary_adjacency(mesh.boundary_faces, len(verts)).astype(bool)
    fetal = np.flatnonzero(labels == FETAL)
    seed = fetal[np.argmax(mesh.boundary_vertex_areas()[fetal])]
    patch = np.zeros(len(verts), bool)
    patch[seed] = True
    patch |= (adj @ patch).astype(bool)
    ring = (adj @ patch).astype(bool) & ~patch
    lab = np.where(labels > 0, MATERNAL, 0)
    lab[ring] = RIM
    lab[patch] = FETAL
    return lab


def meshes(seeds, quick):
    """(name, seed, verts, tets) of the good-run meshes; ``seed`` is None on the 6 mm
    meshes, which get no broken cases (the 8 mm ones and the slabs, seed 0, do)."""
    out = []
    spacings = (8.0,) if quick else (8.0, 6.0)
    for sp in spacings:
        for shape in FAMILIES:
            for seed in range(seeds if sp == 8.0 else 1):
                v, t, _ = phantom_mesh(shape, seed=seed, spacing=sp)
                out.append((f"{shape}-s{seed}-{sp:g}mm", seed if sp == 8.0 else None, v, t))
    if not quick:
        for shape in SLABS:
            v, t, _ = curved_slab_mesh(shape=shape)
            out.append((f"slab-{shape}", 0, v, t))
    return out


def run(name, case, verts, tets, **kw):
    t0 = time.perf_counter()
    r = flatten_mesh(verts, tets, voxel_size=VOXEL, **kw)
    rep = qc.assess(r, voxel_size=VOXEL)
    print(f"  {case:18s} {name:22s} {rep.status:7s} h {r.h:+6.1f} it {r.iterations:3d} "
          f"{time.perf_counter() - t0:4.1f}s {'; '.join(rep.failed)}", flush=True)
    return {"mesh": name, "case": case, "status": rep.status, "failed": rep.failed,
            "checks": rep.to_dict()["checks"]}


def broken_runs(name, v, t):
    """Every broken case on one mesh."""
    lab, mesh = auto_labels(v, t)
    h_ref = half_height_from_mesh(mesh.verts, mesh.tets, mesh.boundary_faces)
    rows = []
    with upside_down_start():
        rows.append(run(name, "upside_down_start", v, t))
    rows.append(run(name, "h_far_high", v, t, h=3.0 * h_ref))
    rows.append(run(name, "h_far_low", v, t, h=h_ref / 3.0))
    rows.append(run(name, "rim_40", v, t, labels=widen_rim(v, t, lab, 0.40)))
    rows.append(run(name, "rim_80", v, t, labels=widen_rim(v, t, lab, 0.80)))
    rows.append(run(name, "spur_as_fetal", v, t, labels=spur_as_fetal(v, t, lab)))
    rows.append(run(name, "not_converged", v, t, max_iter=2))
    rows.append(run(name, "swap_sides", v, t, swap_sides=True))
    return rows


def summarise(rows):
    cases = ["good"] + sorted({r["case"] for r in rows} - {"good"})
    print("\nper check: min / max over the runs of each case")
    print(f"{'check':30s}" + "".join(f"{c:>22s}" for c in cases))
    for label, get in CHECKS:
        line = f"{label:30s}"
        for c in cases:
            vals = np.array([get(r["checks"]) for r in rows if r["case"] == c], float)
            vals = vals[np.isfinite(vals)]
            line += (f"{vals.min():>11.4g}/{vals.max():<10.4g}" if len(vals)
                     else f"{'-':>22s}")
        print(line)
    print("\nverdicts (suspect / runs) and the checks that failed")
    for c in cases:
        sel = [r for r in rows if r["case"] == c]
        why = sorted({f for r in sel for f in r["failed"]})
        print(f"  {c:18s} {sum(r['status'] == 'suspect' for r in sel):3d} / {len(sel):3d}  "
              f"{', '.join(why)}")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seeds", type=int, default=4, help="seeds per family (8 mm meshes)")
    ap.add_argument("--broken-seeds", type=int, default=2,
                    help="seeds per family for the broken cases")
    ap.add_argument("--quick", action="store_true", help="8 mm meshes only, no slabs")
    ap.add_argument("--json", help="write every run's checks here")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    rows = []
    print("good runs")
    ms = meshes(args.seeds, args.quick)
    for name, _, v, t in ms:
        rows.append(run(name, "good", v, t))
    print("broken runs")
    for name, seed, v, t in ms:
        if seed is not None and seed < args.broken_seeds:
            rows += broken_runs(name, v, t)
    summarise(rows)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(rows, f, indent=1)


if __name__ == "__main__":
    main()
