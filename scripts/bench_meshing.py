"""Compare mask meshers on phantom masks: lattice (torch_flatten.meshing), fTetWild, TetGen.

    python scripts/bench_meshing.py                              # all methods, 3 grids
    python scripts/bench_meshing.py --methods lattice tetgen --grids 3iso 0.8x0.8x4

Per case and method: seconds (mask -> mesh, mask loading excluded), whether two runs gave
identical arrays, tet count, min dihedral angle, min radius ratio, the distance (mm) of
boundary vertices to the true phantom surface (``|Phantom.flat_excess|`` of their
inverse-mapped positions: RMS and 95th percentile), the terrace measure (the same RMS
over boundary vertices on the fetal / maternal faces only) and the mesh volume over the
mask volume.  TetGen needs ``pip install tetgen`` (benchmark only) and a closed surface at
the target resolution; it is given the lattice mesh's boundary (so its boundary figures
are the lattice's; its time excludes the lattice run).
"""
from __future__ import annotations

import argparse
import hashlib
import time

import numpy as np

from torch_flatten.mesh import TetMesh
from torch_flatten.meshing import mesh_mask, tet_quality
from torch_flatten.phantoms import make_phantom

GRIDS = {"3iso": (3.0, 3.0, 3.0), "1.5x1.5x4": (1.5, 1.5, 4.0), "0.8x0.8x4": (0.8, 0.8, 4.0)}


def tetgen_mesh(surface_verts, surface_faces, target_tets):
    """TetGen (quality, max volume) inside a given closed surface."""
    import tetgen

    t0 = time.perf_counter()
    p = surface_verts[surface_faces]
    vol = abs(np.einsum("ij,ij->i", p[:, 0], np.cross(p[:, 1], p[:, 2])).sum() / 6.0)
    tg = tetgen.TetGen(np.asarray(surface_verts, np.float64),
                       np.asarray(surface_faces, np.int32))
    v, t, _, _ = tg.tetrahedralize(quality=True, minratio=1.5, mindihedral=10.0,
                                   maxvolume=1.4 * vol / target_tets, quiet=True)
    t = np.asarray(t, np.int64)
    e = v[t[:, 1:]] - v[t[:, :1]]
    neg = np.linalg.det(e) < 0
    t[neg, 2], t[neg, 3] = t[neg, 3].copy(), t[neg, 2].copy()
    used, t = np.unique(t, return_inverse=True)
    return v[used], t.reshape(-1, 4), {"seconds": time.perf_counter() - t0}


def run(method, mask, affine, target, surface):
    if method == "tetgen":
        if surface is None:
            raise RuntimeError("tetgen needs the lattice run first (its surface)")
        return tetgen_mesh(*surface, target)
    return mesh_mask(mask, affine, target_tets=target, method=method)


def measure(ph, mask, affine, verts, tets):
    mesh = TetMesh(verts, tets)
    dmin, _, rr = tet_quality(mesh.verts, mesh.tets)
    bv = mesh.boundary_vertices
    world = mesh.verts[bv]
    flat, _ = ph.to_flat(world)
    d = np.abs(ph.flat_excess(flat))
    side = ph.side_labels(world)
    faces = np.isin(side, (1, 2))
    vox = np.prod(np.linalg.norm(affine[:3, :3], axis=0))
    return {"tets": mesh.n_tets, "flipped_in": mesh.n_flipped_input,
            "min_dih": float(dmin.min()), "min_rr": float(rr.min()),
            "rms": float(np.sqrt(np.mean(d ** 2))), "p95": float(np.percentile(d, 95)),
            "terrace": float(np.sqrt(np.mean(d[faces] ** 2))),
            "vol": float(mesh.volumes().sum() / (mask.sum() * vox))}


def digest(v, t):
    return hashlib.sha256(np.ascontiguousarray(v).tobytes()
                          + np.ascontiguousarray(t).tobytes()).hexdigest()[:12]


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--methods", nargs="+", default=["lattice", "ftetwild", "tetgen"])
    ap.add_argument("--grids", nargs="+", default=list(GRIDS))
    ap.add_argument("--shape", default="bowl")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--target", type=int, default=6500)
    ap.add_argument("--repeats", type=int, default=2, help="runs per method (determinism)")
    args = ap.parse_args()
    print("| grid | method | s (run 1) | identical | tets | min dih | min rr | bnd rms mm "
          "| bnd p95 mm | terrace rms mm | vol/mask |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for g in args.grids:
        ph = make_phantom(args.shape, args.seed, voxel_size=GRIDS[g])
        r = ph.rasterize()
        mask, affine = r["mask"].astype(bool), r["affine"]
        surface = None
        for method in args.methods:
            runs = []
            for _ in range(args.repeats):
                t0 = time.perf_counter()
                try:
                    v, t, _info = run(method, mask, affine, args.target, surface)
                except Exception as exc:  # a failing competitor is a result, not a crash
                    runs.append((time.perf_counter() - t0, None, f"{type(exc).__name__}: {exc}"))
                    break
                runs.append((time.perf_counter() - t0, (v, t), digest(v, t)))
            sec, res, dg = runs[0]
            if res is None:
                print(f"| {g} | {method} | {sec:.1f} | failed: {dg[:60]} |")
                continue
            if method == "lattice":
                lm = TetMesh(*res)
                surface = (lm.verts, lm.boundary_faces)
            same = "yes" if len({x[2] for x in runs}) == 1 else "no"
            same = same if len(runs) > 1 else "-"
            m = measure(ph, mask, affine, *res)
            print(f"| {g} | {method} | {sec:.1f} | {same} | {m['tets']} | {m['min_dih']:.1f} "
                  f"| {m['min_rr']:.3f} | {m['rms']:.2f} | {m['p95']:.2f} | {m['terrace']:.2f} "
                  f"| {m['vol']:.3f} |", flush=True)


if __name__ == "__main__":
    main()
