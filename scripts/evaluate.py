#!/usr/bin/env python
"""Reproduce the paper's evaluation (Section 3) on phantoms with ground truth.

Two modes:

- ``--mode mesh`` (default, fast, no NIfTI): each phantom of the cohort is meshed on the
  structured Kuhn grid (:func:`torch_flatten.phantoms.phantom_mesh`) and flattened with
  :func:`torch_flatten.flatten_mesh` (its own side labels and ``h`` unless ``--oracle``).
- ``--mode pipeline``: the cohort is written as NIfTI (or read from INPUT, a folder with
  ``manifest.csv``: ``id,seg,image[,truth]``) and each subject run through
  :func:`torch_flatten.pipeline.flatten_subject`; metrics come from its outputs.

Outputs in ``--out``: ``subjects.csv`` (one row per subject), ``table.md`` /
``table.csv`` (the paper's table, ground-truth accuracy, 2D-baseline comparison and the
targets met), ``lambda_sweep.png`` / ``lambda_sweep.csv``, ``distortions.png`` and
``baseline.png``.

Examples::

    python scripts/evaluate.py --quick --out eval_quick          # 4 phantoms, ~1-2 min
    python scripts/evaluate.py --n 28 --out eval_mesh            # paper-size cohort
    python scripts/evaluate.py --mode pipeline --n 28 --out eval_full
    python scripts/evaluate.py path/to/cohort --mode pipeline --out eval_user
"""
from __future__ import annotations

import argparse
import csv
import json
import math
import os
import time

import numpy as np

from torch_flatten import phantoms as P
from torch_flatten.baseline2d import compare_2d_baseline
from torch_flatten.evaluation import (inplane_error, side_label_accuracy, template_term,
                                     texture_correlation, volume_weights)

FAMILIES = ("bowl", "wrap", "fold", "saddle", "flat")

#: The targets (issue 5); ``fold`` in-plane error is reported, not required.
TARGETS = {
    "flipped_tets": 0,
    "template_distance_median_vox": 0.09,
    "template_distance_subject_median_max_vox": 0.30,
    "distortion_above_min_median": 0.039,
    "side_label_accuracy_min": 0.95,
    "inplane_error_median_vox": 1.0,      # caps (bowls) and wraps
}


# --------------------------------------------------------------------------------------
# One subject
# --------------------------------------------------------------------------------------
def _common_row(sid, shape, voxel, m):
    td = m["template_distance_vox"]
    return {"id": sid, "shape": shape, "voxel_mm": voxel,
            "n_tets": m.get("n_tets"), "flipped_tets": m.get("flipped_tets"),
            "template_distance_median": td["median"], "template_distance_p95": td["p95"],
            "template_distance_max": td["max"],
            "distortion_above_min": m["distortion_above_min"],
            "log2_detJ_mean": m["log2_detJ"]["mean"], "log2_detJ_std": m["log2_detJ"]["std"],
            "log2_edge_mean": m["log2_edge_ratio"]["mean"],
            "log2_edge_std": m["log2_edge_ratio"]["std"],
            "iterations": m.get("iterations"), "converged": m.get("converged"),
            "h_mm": m.get("h_mm")}


def evaluate_mesh_subject(sid, ph, *, spacing=6.0, layers=2, oracle=False, oracle_h=False,
                          lam=1.0, solver_options=None, baseline=True):
    """Mesh-level evaluation of one phantom: returns ``(row, per_tet)``.

    ``oracle`` gives the solver the true labels and ``h``; ``oracle_h`` the true ``h`` only.
    """
    import torch_flatten
    verts, tets, truth = P.phantom_mesh(ph, spacing=spacing, layers=layers)
    voxel = float(min(ph.voxel_size))
    kw = dict(solver_options or {})
    if oracle:
        kw.update(labels=truth["labels"], h=truth["h"])
    elif oracle_h:
        kw.update(h=truth["h"])
    t0 = time.perf_counter()
    res = torch_flatten.flatten_mesh(verts, tets, lam=lam, voxel_size=voxel, **kw)
    secs = time.perf_counter() - t0
    keep = np.flatnonzero(res.vertex_map >= 0)
    order = np.empty(len(keep), np.int64)
    order[res.vertex_map[keep]] = keep          # result index -> input index
    tflat = truth["flat"][order]
    tlab = truth["labels"][order]
    row = _common_row(sid, ph.shape, voxel, res.metrics)
    row["seconds"] = secs
    row["h_true_mm"] = truth["h"]
    row["offcentre"] = bool(np.hypot(*ph.thick_offset) > 0)
    row["thickness_ratio"] = ph.t_center / ph.t_rim
    sa = side_label_accuracy(res.labels, tlab)
    row["side_accuracy"] = sa["accuracy"]
    row["true_side_in_rim"] = sa["true_side_in_rim"]
    ip = inplane_error(res.verts[:, :2], tflat[:, :2], voxel)
    row.update({"inplane_error_median": ip["median"], "inplane_error_p95": ip["p95"],
                "inplane_scale": ip["scale"]})
    if baseline:
        b = compare_2d_baseline(res.verts, res.rest_verts, res.tets, voxel)
        row.update({k: b[k] for k in ("baseline_areal", "baseline_metric", "volumetric_areal",
                                      "volumetric_metric", "volumetric_areal_raw",
                                      "volumetric_metric_raw", "n_surfaces", "n_skipped",
                                      "baseline_flipped")})
    per_tet = {"w": volume_weights(res.rest_verts, res.tets), "log2_detJ": res.log2_detJ,
               "log2_edge": res.log2_edge_ratio}
    return row, per_tet


def _read_vtu(path):
    """(points, tets, point_data) of a .vtu written by the pipeline."""
    import meshio
    m = meshio.read(path)
    return np.asarray(m.points, float), m.cells_dict["tetra"].astype(np.int64), m.point_data


def evaluate_pipeline_subject(sid, seg, image, truth_path, out_dir, *, lam=1.0,
                              target_tets=6500, force=False, baseline=True, shape=None):
    """Full-pipeline evaluation of one subject from NIfTI: returns ``(row, per_tet)``.

    Reuses ``out_dir`` when it already holds ``metrics.json`` (and ``force`` is off)."""
    import nibabel as nib
    from torch_flatten.pipeline import flatten_subject
    t0 = time.perf_counter()
    if force or not os.path.exists(os.path.join(out_dir, "metrics.json")):
        flatten_subject(seg, image, out_dir, lam=lam, target_tets=target_tets, force=True)
    secs = time.perf_counter() - t0
    with open(os.path.join(out_dir, "metrics.json")) as f:
        m = json.load(f)
    truth = P.load_truth(truth_path) if truth_path and os.path.exists(truth_path) else None
    ph = truth["phantom"] if truth is not None else None
    voxel = float(min(nib.load(seg).header.get_zooms()[:3]))
    row = _common_row(sid, shape or (ph.shape if ph else ""), voxel, m)
    row["seconds"] = float(m.get("seconds", {}).get("total", secs))
    rest, tets, point_data = _read_vtu(os.path.join(out_dir, "mesh_original.vtu"))
    flat = np.asarray(point_data["flat_coords"], float)
    labels = np.asarray(point_data["labels"])
    if truth is not None:
        row["h_true_mm"] = truth["h"]
        row["offcentre"] = bool(np.hypot(*ph.thick_offset) > 0)
        row["thickness_ratio"] = ph.t_center / ph.t_rim
        # Side labels of the mesh's boundary vertices by the nearest true surface.
        sa = side_label_accuracy(labels, ph.side_labels(rest))
        row["side_accuracy"] = sa["accuracy"]
        row["true_side_in_rim"] = sa["true_side_in_rim"]
        # In-plane error at voxel level: coords.nii.gz vs truth.
        rec = np.asarray(nib.load(os.path.join(out_dir, "coords.nii.gz")).dataobj, float)
        tc = truth["coords"].astype(float)
        both = np.isfinite(rec).all(-1) & np.isfinite(tc).all(-1)
        ip = inplane_error(rec[both][:, :2], tc[both][:, :2], voxel)
        row.update({"inplane_error_median": ip["median"], "inplane_error_p95": ip["p95"],
                    "inplane_scale": ip["scale"]})
        row["texture_corr"], row["texture_corr_inner"] = texture_correlation(
            out_dir, ph, rec[both], tc[both])
        # The ceiling: the input image against the same noise-free texture.
        if image:
            im = np.asarray(nib.load(image).dataobj, float)
            im = im.mean(-1) if im.ndim == 4 else im
            m_in = np.isfinite(tc).all(-1)
            row["texture_corr_input"] = float(np.corrcoef(im[m_in], ph.texture(tc[m_in]))[0, 1])
    if baseline:
        b = compare_2d_baseline(flat, rest, tets, voxel)
        row.update({k: b[k] for k in ("baseline_areal", "baseline_metric", "volumetric_areal",
                                      "volumetric_metric", "volumetric_areal_raw",
                                      "volumetric_metric_raw", "n_surfaces", "n_skipped",
                                      "baseline_flipped")})
    from torch_flatten.metrics import map_metrics
    _, per = map_metrics(rest, flat, tets, labels, m.get("h_mm", 1.0), voxel)
    per_tet = {"w": volume_weights(rest, tets), "log2_detJ": per["log2_detJ"],
               "log2_edge": per["log2_edge_ratio"]}
    return row, per_tet


# --------------------------------------------------------------------------------------
# Cohort, table, figures
# --------------------------------------------------------------------------------------
def _fin(x):
    x = np.asarray([v for v in x if v is not None], float)
    return x[np.isfinite(x)]


def summarize(rows):
    """The paper's table plus ground truth, baseline and targets: dict of numbers."""
    g = lambda k: _fin([r.get(k) for r in rows])  # noqa: E731
    out = {"n_subjects": len(rows)}
    td, dist = g("template_distance_median"), g("distortion_above_min")
    out["template_distance_median_vox"] = float(np.median(td)) if len(td) else math.nan
    out["template_distance_subject_median_max_vox"] = float(td.max()) if len(td) else math.nan
    tmax = g("template_distance_max")
    out["template_distance_max_vox"] = float(tmax.max()) if len(tmax) else math.nan
    out["distortion_above_min_median"] = float(np.median(dist)) if len(dist) else math.nan
    out["distortion_above_min_max"] = float(dist.max()) if len(dist) else math.nan
    for k in ("iterations", "seconds"):
        v = g(k)
        out[f"{k}_median"] = float(np.median(v)) if len(v) else math.nan
        out[f"{k}_max"] = float(v.max()) if len(v) else math.nan
    out["flipped_tets_total"] = int(g("flipped_tets").sum())
    out["converged"] = int(sum(bool(r.get("converged")) for r in rows))
    fam = {}
    for f in FAMILIES:
        rs = [r for r in rows if r.get("shape") == f]
        if not rs:
            continue
        sa = _fin([r.get("side_accuracy") for r in rs])
        ip = _fin([r.get("inplane_error_median") for r in rs])
        ip95 = _fin([r.get("inplane_error_p95") for r in rs])
        tdf = _fin([r.get("template_distance_median") for r in rs])
        df = _fin([r.get("distortion_above_min") for r in rs])
        fam[f] = {"n": len(rs),
                  "side_accuracy_min": float(sa.min()) if len(sa) else math.nan,
                  "side_accuracy_median": float(np.median(sa)) if len(sa) else math.nan,
                  "inplane_error_median": float(np.median(ip)) if len(ip) else math.nan,
                  "inplane_error_max_of_medians": float(ip.max()) if len(ip) else math.nan,
                  "inplane_error_p95_median": float(np.median(ip95)) if len(ip95) else math.nan,
                  "template_distance_median": float(np.median(tdf)) if len(tdf) else math.nan,
                  "distortion_above_min_median": float(np.median(df)) if len(df) else math.nan}
    out["families"] = fam
    for k in ("texture_corr", "texture_corr_inner", "texture_corr_input"):
        tc = g(k)
        out[f"{k}_median"] = float(np.median(tc)) if len(tc) else math.nan
    # 2D baseline vs volumetric, paired over subjects.
    pair = [r for r in rows if r.get("baseline_areal") is not None
            and np.isfinite(r.get("baseline_areal", np.nan))]
    if pair:
        from scipy.stats import wilcoxon
        for kind in ("areal", "metric"):
            b = np.array([r[f"baseline_{kind}"] for r in pair])
            v = np.array([r[f"volumetric_{kind}"] for r in pair])
            out[f"baseline_{kind}_median"] = float(np.median(b))
            out[f"volumetric_{kind}_median"] = float(np.median(v))
            out[f"volumetric_better_{kind}"] = int((v < b).sum())
            try:
                p = float(wilcoxon(v, b, alternative="less").pvalue) if len(pair) > 1 else math.nan
            except ValueError:
                p = math.nan
            out[f"wilcoxon_p_{kind}"] = p
        out["baseline_subjects"] = len(pair)
    out["targets"] = check_targets(out)
    return out


def check_targets(s):
    """Each target: (measured, threshold, met)."""
    t = {}
    t["no flipped tets (all subjects)"] = (s["flipped_tets_total"], 0, s["flipped_tets_total"] == 0)
    t["template distance median <= 0.09 vox"] = (
        s["template_distance_median_vox"], 0.09, s["template_distance_median_vox"] <= 0.09)
    t["every subject's template distance median <= 0.30 vox"] = (
        s["template_distance_subject_median_max_vox"], 0.30,
        s["template_distance_subject_median_max_vox"] <= 0.30)
    t["distortion above minimum median <= 3.9 %"] = (
        100 * s["distortion_above_min_median"], 3.9, s["distortion_above_min_median"] <= 0.039)
    for f, d in s["families"].items():
        t[f"side labels >= 95 % correct ({f}, worst subject)"] = (
            d["side_accuracy_min"], 0.95, d["side_accuracy_min"] >= 0.95)
    for f in ("bowl", "wrap"):
        if f in s["families"]:
            d = s["families"][f]
            t[f"in-plane error median <= 1 vox ({f})"] = (
                d["inplane_error_median"], 1.0, d["inplane_error_median"] <= 1.0)
    if "baseline_subjects" in s:
        n = s["baseline_subjects"]
        for kind in ("areal", "metric"):
            k = s[f"volumetric_better_{kind}"]
            t[f"volumetric beats 2D baseline ({kind}, every subject)"] = (k, n, k == n)
    return {k: {"measured": v[0], "threshold": v[1], "met": bool(v[2])} for k, v in t.items()}


def _print_row(sid, row, extra):
    """One progress line of a subject's headline figures (plus ``extra``)."""
    keys = ("template_distance_median", "distortion_above_min", "side_accuracy",
            "inplane_error_median", extra, "seconds", "error")
    print(f"{sid}: " + ", ".join(f"{k}={_fmt(v)}" for k, v in row.items() if k in keys),
          flush=True)


def _fmt(x, nd=3):
    if x is None:
        return ""
    if isinstance(x, (bool, np.bool_)):
        return "yes" if x else "no"
    if isinstance(x, (int, np.integer)):
        return str(int(x))
    try:
        if not np.isfinite(x):
            return "n/a"
    except TypeError:
        return str(x)
    return f"{x:.{nd}g}" if abs(x) < 1e-3 and x != 0 else f"{x:.{nd}f}"


def code_version():
    """``<commit>`` of the checkout, ``+dirty`` when torch_flatten/ has local changes."""
    import subprocess
    root = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..")
    try:
        head = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=root, text=True,
                              capture_output=True, timeout=10).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--", "torch_flatten"],
                               cwd=root, text=True, capture_output=True, timeout=10).stdout.strip()
        return (head or "unknown") + ("+dirty" if dirty else "")
    except Exception:  # noqa: BLE001 - not a git checkout
        import torch_flatten
        return torch_flatten.__version__


def write_table(out, s, mode):
    """``table.md`` and ``table.csv``: the paper's numbers and ours."""
    lines = [f"# Evaluation ({mode} level, {s['n_subjects']} subjects)", "",
             f"Code: {s.get('code', code_version())}; solver options: "
             f"{s.get('solver', {}) or 'defaults'}.", "",
             "| quantity | median | max | paper |", "|---|---|---|---|"]
    csv_rows = []

    def add(name, med, mx, paper):
        lines.append(f"| {name} | {_fmt(med)} | {_fmt(mx)} | {paper} |")
        csv_rows.append({"quantity": name, "median": med, "max": mx, "paper": paper})

    add("template distance (voxels; per-subject median)", s["template_distance_median_vox"],
        s["template_distance_subject_median_max_vox"], "0.09 / 0.30")
    add("template distance (voxels; any vertex)", math.nan, s["template_distance_max_vox"], "")
    add("distortion above minimum (%)", 100 * s["distortion_above_min_median"],
        100 * s["distortion_above_min_max"], "3.87 / 9.04")
    add("iterations", s["iterations_median"], s["iterations_max"], "4083 (mean)")
    add("seconds (mesh: flatten_mesh; pipeline: whole subject)", s["seconds_median"],
        s["seconds_max"], "< 1200 (GPU)")
    lines += ["", f"Flipped tets over all subjects: {s['flipped_tets_total']}; converged "
              f"(gradient tolerance): {s['converged']} / {s['n_subjects']}.", ""]
    gt = ["## Ground truth, per shape family", "",
              "| family | n | side labels correct (worst / median) | in-plane error median "
              "(vox; median / worst subject) | in-plane p95 (vox, median) | template dist. "
              "median (vox) | distortion above min (%) |", "|---|---|---|---|---|---|---|"]
    if s["families"]:
        lines += gt
    for f, d in s["families"].items():
        lines.append(f"| {f} | {d['n']} | {_fmt(d['side_accuracy_min'])} / "
                     f"{_fmt(d['side_accuracy_median'])} | {_fmt(d['inplane_error_median'])} / "
                     f"{_fmt(d['inplane_error_max_of_medians'])} | "
                     f"{_fmt(d['inplane_error_p95_median'])} | "
                     f"{_fmt(d['template_distance_median'])} | "
                     f"{_fmt(100 * d['distortion_above_min_median'])} |")
        for k, v in d.items():
            csv_rows.append({"quantity": f"{f}:{k}", "median": v, "max": "", "paper": ""})
    if np.isfinite(s.get("texture_corr_median", math.nan)):
        lines += ["", f"Correlation of flat_image with the true flat texture (median over "
                  f"subjects): {_fmt(s['texture_corr_median'])} (all of flat_mask), "
                  f"{_fmt(s['texture_corr_inner_median'])} (flat_mask eroded by one voxel); "
                  f"the input image against the same texture (noise ceiling): "
                  f"{_fmt(s['texture_corr_input_median'])}."]
    if "baseline_subjects" in s:
        lines += ["", "## 2D baseline (Miao et al., emulated) vs volumetric, same surfaces", "",
                  "Mean |log2| distortion, both normalised to zero mean log-distortion; "
                  "median over subjects; Wilcoxon signed-rank (volumetric < baseline).", "",
                  "| distortion | 2D baseline | volumetric | subjects volumetric better | p |",
                  "|---|---|---|---|---|"]
        for kind in ("areal", "metric"):
            lines.append(f"| {kind} | {_fmt(s[f'baseline_{kind}_median'])} | "
                         f"{_fmt(s[f'volumetric_{kind}_median'])} | "
                         f"{s[f'volumetric_better_{kind}']} / {s['baseline_subjects']} | "
                         f"{_fmt(s[f'wilcoxon_p_{kind}'])} |")
            csv_rows.append({"quantity": f"baseline_{kind}", "median": s[f"baseline_{kind}_median"],
                             "max": "", "paper": ""})
            csv_rows.append({"quantity": f"volumetric_{kind}",
                             "median": s[f"volumetric_{kind}_median"], "max": "",
                             "paper": f"p={s[f'wilcoxon_p_{kind}']:.2g}"})
    lines += ["", "## Targets", "", "| target | measured | met |", "|---|---|---|"]
    for k, v in s["targets"].items():
        lines.append(f"| {k} | {_fmt(v['measured'])} | {'yes' if v['met'] else '**no**'} |")
        csv_rows.append({"quantity": f"target: {k}", "median": v["measured"],
                         "max": v["threshold"], "paper": "met" if v["met"] else "NOT met"})
    with open(os.path.join(out, "table.md"), "w") as f:
        f.write("\n".join(lines) + "\n")
    with open(os.path.join(out, "table.csv"), "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=["quantity", "median", "max", "paper"])
        w.writeheader()
        w.writerows(csv_rows)
    return "\n".join(lines)


def write_subjects(out, rows):
    keys = []
    for r in rows:
        keys += [k for k in r if k not in keys]
    with open(os.path.join(out, "subjects.csv"), "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=keys)
        w.writeheader()
        w.writerows(rows)


def _whist(ax, vals, w, label, bins):
    ax.hist(vals, bins=bins, weights=w / w.sum(), histtype="step", lw=1.5, label=label)


def plot_distortions(out, rows, per_tets):
    """Fig. 2b: volume-weighted distributions over all tets and of per-subject means."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.8))
    n = len(per_tets)
    d = np.concatenate([p["log2_detJ"] for p in per_tets])
    wd = np.concatenate([p["w"] / n for p in per_tets])
    e = np.concatenate([p["log2_edge"].ravel() for p in per_tets])
    we = np.concatenate([np.repeat(p["w"][:, None] / (6 * n), 6, 1).ravel() for p in per_tets])
    ok = np.isfinite(d)
    lim = max(0.2, float(np.nanpercentile(np.abs(np.concatenate([d[ok], e])), 99.9)))
    bins = np.linspace(-lim, lim, 81)
    _whist(axes[0], d[ok], wd[ok], "log2 det J", bins)
    _whist(axes[0], e, we, "log2 edge ratio", bins)
    axes[0].set_title("All tets (volume weighted)")
    axes[0].set_xlabel("log2"); axes[0].legend(fontsize=8)
    md = [r["log2_detJ_mean"] for r in rows]
    me = [r["log2_edge_mean"] for r in rows]
    axes[1].boxplot([md, me])
    axes[1].set_xticks([1, 2], ["log2 det J", "log2 edge"])
    for i, v in enumerate((md, me)):
        axes[1].plot(np.full(len(v), i + 1) + np.linspace(-0.08, 0.08, len(v)), v, ".", alpha=0.6)
    axes[1].axhline(0, color="k", lw=0.5)
    axes[1].set_title(f"Per-subject means (n={len(rows)})")
    sd = [r["log2_detJ_std"] for r in rows]
    se = [r["log2_edge_std"] for r in rows]
    axes[2].boxplot([sd, se])
    axes[2].set_xticks([1, 2], ["log2 det J", "log2 edge"])
    axes[2].set_title("Per-subject standard deviations")
    fig.tight_layout()
    fig.savefig(os.path.join(out, "distortions.png"), dpi=120)
    plt.close(fig)


def plot_baseline(out, rows):
    """Fig. 4 left: per-subject distortion, 2D baseline vs volumetric."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    rs = [r for r in rows if np.isfinite(r.get("baseline_areal", np.nan))]
    if not rs:
        return
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.8))
    x = np.arange(len(rs))
    for ax, kind in zip(axes, ("areal", "metric")):
        ax.plot(x, [r[f"baseline_{kind}"] for r in rs], "o", label="2D baseline (disc)")
        ax.plot(x, [r[f"volumetric_{kind}"] for r in rs], "s", label="volumetric")
        ax.set_xticks(x)
        ax.set_xticklabels([r["id"] for r in rs], rotation=90, fontsize=6)
        ax.set_ylabel(f"mean |log2| {kind} distortion")
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(os.path.join(out, "baseline.png"), dpi=120)
    plt.close(fig)


def lambda_sweep(out, phs, lams, *, spacing=6.0, layers=2, oracle=False, solver_options=None):
    """Fig. 2a: final template term and distortion above minimum for each lambda."""
    import torch_flatten
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    rows = []
    for sid, ph in phs:
        verts, tets, truth = P.phantom_mesh(ph, spacing=spacing, layers=layers)
        voxel = float(min(ph.voxel_size))
        kw = dict(solver_options or {})
        if oracle:
            kw.update(labels=truth["labels"], h=truth["h"])
        for lam in lams:
            res = torch_flatten.flatten_mesh(verts, tets, lam=float(lam), voxel_size=voxel, **kw)
            rows.append({"id": sid, "lam": float(lam), "template_term": template_term(res, voxel),
                         "distortion_above_min": res.metrics["distortion_above_min"],
                         "template_distance_median": res.metrics["template_distance_vox"]["median"],
                         "iterations": res.iterations, "converged": res.converged})
    with open(os.path.join(out, "lambda_sweep.csv"), "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.8))
    for sid, _ in phs:
        rr = [r for r in rows if r["id"] == sid]
        lam = [r["lam"] for r in rr]
        axes[0].loglog(lam, [max(r["template_term"], 1e-12) for r in rr], "o-", label=sid)
        axes[1].semilogx(lam, [100 * r["distortion_above_min"] for r in rr], "o-", label=sid)
    axes[0].set_xlabel("lambda"); axes[0].set_ylabel("final template term (voxel^2)")
    axes[1].set_xlabel("lambda"); axes[1].set_ylabel("distortion above minimum (%)")
    for ax in axes:
        ax.axvline(1.0, color="k", lw=0.5, ls="--")
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(os.path.join(out, "lambda_sweep.png"), dpi=120)
    plt.close(fig)
    return rows


def _read_manifest(path):
    d = os.path.dirname(os.path.abspath(path))
    rows = []
    with open(path) as f:
        for r in csv.DictReader(f):
            for k in ("seg", "image", "truth"):
                if r.get(k) and not os.path.isabs(r[k]):
                    r[k] = os.path.join(d, r[k])
            if not r.get("truth"):
                cand = os.path.join(os.path.dirname(r["seg"]), f"{r['id']}_truth.npz")
                r["truth"] = cand if os.path.exists(cand) else ""
            rows.append(r)
    return rows


def _mesh_worker(args):
    sid, ph, opts = args
    import torch
    torch.set_num_threads(opts.pop("threads", 1))
    try:
        return evaluate_mesh_subject(sid, ph, **opts)
    except Exception as exc:  # report the subject, keep the cohort going
        return {"id": sid, "shape": ph.shape, "error": repr(exc)}, None


def run(args):
    os.makedirs(args.out, exist_ok=True)
    n = args.n if args.n is not None else (4 if args.quick else 28)
    spacing = args.spacing if args.spacing else (10.0 if args.quick else 6.0)
    solver = {}
    if args.max_iter:
        solver["max_iter"] = args.max_iter
    if args.method:
        solver["method"] = args.method
    t0 = time.perf_counter()
    rows, per_tets = [], []
    if args.mode == "mesh":
        if args.input:
            raise SystemExit("mesh mode builds its own phantoms; use --mode pipeline for INPUT")
        if args.quick and args.n is None:
            specs = [(f"q{i + 1:02d}_{s}", P.make_phantom(s, seed=args.seed * 1000 + i))
                     for i, s in enumerate(("bowl", "wrap", "fold", "saddle"))]
        else:
            specs = P.cohort_specs(n, args.seed, "full")
        if args.uniform:
            from dataclasses import replace
            specs = [(sid, replace(ph, t_rim=ph.t_center, thick_offset=(0.0, 0.0)))
                     for sid, ph in specs]
        opts = dict(spacing=spacing, layers=args.layers, oracle=args.oracle,
                    oracle_h=args.oracle_h, lam=args.lam,
                    solver_options=solver, baseline=not args.no_baseline)
        jobs = [(sid, ph, dict(opts, threads=max(1, args.threads))) for sid, ph in specs]
        if args.workers > 1:
            from concurrent.futures import ProcessPoolExecutor
            with ProcessPoolExecutor(args.workers) as ex:
                results = list(ex.map(_mesh_worker, jobs))
        else:
            results = [_mesh_worker(j) for j in jobs]
        for (row, pt), (sid, _) in zip(results, specs):
            rows.append(row)
            if pt is not None:
                per_tets.append(pt)
            _print_row(sid, row, "iterations")
    else:
        if args.input:
            man = args.input if args.input.endswith(".csv") else os.path.join(args.input,
                                                                              "manifest.csv")
            subjects = _read_manifest(man)
        else:
            cdir = os.path.join(args.out, "cohort")
            if not os.path.exists(os.path.join(cdir, "manifest.csv")):
                P.make_cohort(cdir, n=n, seed=args.seed, size="demo" if args.quick else "full",
                              frames=args.frames)
            subjects = _read_manifest(os.path.join(cdir, "manifest.csv"))[:n]
        for r in subjects:
            sdir = os.path.join(args.out, "subjects", r["id"])
            try:
                row, pt = evaluate_pipeline_subject(
                    r["id"], r["seg"], r.get("image") or None, r.get("truth"), sdir,
                    lam=args.lam, target_tets=args.target_tets, force=args.force,
                    baseline=not args.no_baseline, shape=r.get("shape"))
            except Exception as exc:
                row, pt = {"id": r["id"], "shape": r.get("shape", ""), "error": repr(exc)}, None
            rows.append(row)
            if pt is not None:
                per_tets.append(pt)
            _print_row(r["id"], row, "texture_corr")
    ok = [r for r in rows if "error" not in r]
    write_subjects(args.out, rows)
    s = summarize(ok)
    s["failed"] = [r["id"] for r in rows if "error" in r]
    s["code"] = code_version()
    s["solver"] = dict(solver, lam=args.lam, oracle=args.oracle, oracle_h=args.oracle_h,
                       uniform=args.uniform)
    if per_tets:
        plot_distortions(args.out, ok, per_tets)
    if not args.no_baseline:
        plot_baseline(args.out, ok)
    if not args.no_sweep:
        fams = ("bowl",) if args.quick else ("bowl", "fold")
        phs = [(f"sweep_{f}", P.make_phantom(f, seed=args.seed * 1000 + 500)) for f in fams]
        lams = np.logspace(-2, 2, 5 if args.quick else 9)
        lambda_sweep(args.out, phs, lams, spacing=spacing, layers=args.layers,
                     oracle=args.oracle, solver_options=solver)
    text = write_table(args.out, s, args.mode)
    with open(os.path.join(args.out, "summary.json"), "w") as f:
        json.dump(s, f, indent=1, default=float)
    print(text)
    print(f"\n{len(ok)} / {len(rows)} subjects evaluated in {time.perf_counter() - t0:.0f} s; "
          f"outputs in {args.out}")
    return s


def parse_args(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("input", nargs="?", help="folder with manifest.csv, or a manifest CSV "
                    "(pipeline mode); default: generate the phantom cohort")
    ap.add_argument("--out", default="evaluation", help="output folder")
    ap.add_argument("--mode", choices=("mesh", "pipeline"), default="mesh")
    ap.add_argument("--n", type=int, default=None, help="subjects (default 28; 4 with --quick)")
    ap.add_argument("--quick", action="store_true",
                    help="4 phantoms (one per family), coarse meshes, short lambda sweep")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--lam", type=float, default=1.0)
    ap.add_argument("--spacing", type=float, default=None,
                    help="mesh level: grid spacing mm (default 6; 10 with --quick)")
    ap.add_argument("--layers", type=int, default=2)
    ap.add_argument("--oracle", action="store_true",
                    help="mesh level: give the solver the true side labels and h")
    ap.add_argument("--oracle-h", action="store_true",
                    help="mesh level: give the solver the true h (labels still estimated)")
    ap.add_argument("--uniform", action="store_true",
                    help="mesh level: constant-thickness variants of the phantoms")
    ap.add_argument("--max-iter", type=int, default=None)
    ap.add_argument("--method", default=None)
    ap.add_argument("--workers", type=int, default=1, help="mesh level: processes")
    ap.add_argument("--threads", type=int, default=1, help="torch threads per process")
    ap.add_argument("--target-tets", type=int, default=6500)
    ap.add_argument("--frames", type=int, default=1, help="pipeline cohort: image frames (4D)")
    ap.add_argument("--force", action="store_true", help="pipeline: recompute subjects")
    ap.add_argument("--no-sweep", action="store_true")
    ap.add_argument("--no-baseline", action="store_true")
    return ap.parse_args(argv)


if __name__ == "__main__":
    run(parse_args())
