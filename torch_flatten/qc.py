"""Quality control of one flattening: ``ok`` only when no check looks wrong.

The solver's own metrics can look fine on a wrong result: a placenta that started upside
down is fitted with a negative ``h`` (fetal side on the lower plane), and the template
distance of :func:`~torch_flatten.metrics.map_metrics` counts fetal and maternal vertices
only, so a rim that swallowed most of the boundary goes unmeasured.  :func:`assess`
measures every boundary vertex, the share of the boundary each label holds, ``h``
against an independent estimate, the distortion and the solve itself, and returns a
:class:`QCReport` whose ``status`` is ``"suspect"`` with a reason for each failed check.

Thresholds (:data:`DEFAULT_THRESHOLDS`) were set with ``scripts/measure_qc.py``: 29 good
runs (phantom meshes of the 5 families, seeds 0-3 at 8 mm and seed 0 at 6 mm spacing, the
four 12 x 8 cm slabs; 3 mm voxels; two runs, whose labels on the small slabs differed)
and 7 broken cases on 14 of those meshes.  Worst good value, mildest broken value:

============================  ==============  ====================================  =======
check                         good (worst)    broken (mildest, case)                limit
============================  ==============  ====================================  =======
h > 0                         min +7.9 mm     max -7.9 mm (upside-down start)       > 0
h / reference h               0.99 - 1.16     0.33 / 3.0 (h fixed 3x off)           0.6-1.7
distortion above minimum      max 0.029       min 0.15 (spur as the fetal side)     0.12
template dist. all, median    max 0.093 vox   min 1.03 (h 3x too low)               0.5
template dist. all, p95       max 3.10 vox *  min 2.07 (spur)                       4.0
rim outside the slab (share)  max 0.15        min 0.42 (h 3x too low)               0.3
rim area share                max 0.64        min 0.82 (rim grown to 80 %)          0.78
rim vertex share              max 0.71        min 0.82 (rim grown to 80 %)          0.78
rim half width (voxels)       5 (always)      (the measured bilobed run: 34 mm)     6
fetal / maternal area share   min 0.148       max 0.012 (spur)                      0.05
iterations (newton)           max 11          9-145 (spur; measured saddle: 268)    60
converged                     always          never (max_iter 2)                    True
============================  ==============  ====================================  =======

(*) on the pipeline's lattice meshes: 1.54 on the demo fold at 6,500 tets, 3.10 at 800;
1.35 on the phantom meshes.  The spur and the low h are caught by other checks.

Not separable, and left alone: a rim grown to 40 % of the area (0.42-0.62, inside the
good range: a 15 mm rim already holds 35-45 % of a full-size phantom's boundary).

Turning a placenta over (``swap_sides=True``) on a phantom gives the same map rotated
by 180 degrees (same metrics to 1e-9): no geometric check can see it.  What can is the
side vote's margin (``metrics["sides"]["margin"]``), checked here as well (below
:data:`~torch_flatten.sides.SIDE_MARGIN` unless the sides were given or swapped by
hand), and the preview of :mod:`torch_flatten.preview`.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .mesh import boundary_faces as _boundary_faces, triangle_areas_normals
from .metrics import count_flipped
from .sides import SIDE_MARGIN
from .template import FETAL, MATERNAL, RIM, half_height_from_mesh

__all__ = ["QCReport", "assess", "measure", "judge", "boundary_template_distance",
           "label_shares", "DEFAULT_THRESHOLDS"]

DEFAULT_THRESHOLDS = {
    # Fitted h over the reference h (distance transform of the mask, else the mesh
    # depth): good 0.99-1.16; h fixed 3x off: 0.33 / 3.0.
    "h_ratio_min": 0.6,
    "h_ratio_max": 1.7,
    # Good max 0.028 (the paper reports up to 0.090 on real data); broken: a spur as the
    # fetal side 0.15, h fixed 3x too high 0.44, the measured crumpled saddle 1.52.
    "distortion_above_min_max": 0.12,
    # Over all boundary vertices (voxels).  Median: good max 0.092; h fixed 3x too low
    # 1.03, spur 1.32, the measured crumpled saddle 1.39 (fetal + maternal only).
    "template_distance_median_vox_max": 0.5,
    # p95: good max 1.35 on the Kuhn-grid phantoms, but the pipeline's lattice meshes
    # reach 1.54 (demo fold, 6,500 tets) and 3.10 (the same at 800 tets, otherwise
    # plausible: sides median 0.10, distortion 0.003) where the free rim bulges past the
    # planes; spur 2.07 and h 3x too low 2.13 are caught by the distortion, side-share
    # and h checks as well, so the p95 bound only catches gross failures.
    "template_distance_p95_vox_max": 4.0,
    # Rim vertices more than a voxel outside the slab |z| <= h: good max 0.15; h fixed 3x
    # too low 0.42.
    "rim_outside_share_max": 0.3,
    # Share of the boundary area in the rim: good 0.35-0.45 on full-size phantoms, up to
    # 0.62 on the 12 x 8 cm slabs and 0.64 on the half-size phantom families (the fixed
    # 5-voxel rim is wide there); the rim grown to 80 % here 0.82, the measured bilobed
    # failure 0.83 (of the vertices).
    "rim_area_share_max": 0.78,
    # The same by vertex count: good max 0.62 on the phantom meshes, 0.71 on a half-size
    # lobulated phantom through the pipeline; the rim grown to 80 %: 0.82.
    "rim_vertex_share_max": 0.78,
    # Rim half width the labelling ended at (voxels): 5 (the default rim_voxels) on every
    # good run; each widening (to keep a side in one piece) adds 2.5, the measured
    # bilobed failure ended at 34 mm.  Assumes rim_voxels=5.
    "rim_width_vox_max": 6.0,
    # Each side a large part of the boundary area: good min 0.148 (small slab bowl), a
    # spur as the fetal side max 0.012.
    "side_area_share_min": 0.05,
    # Iterations by method.  Newton: good max 11 here, 13 on the README's tube; a spur
    # as a side 9-147, the measured crumpled saddle 268.  lbfgs / preconditioned: ~3x
    # the README's worst (112 / 204), not measured here; "gd" has no cap.
    "iterations_max": {"newton": 60, "lbfgs": 300, "preconditioned": 600},
    # The side vote (sides.py): below this the fetal/maternal choice is a coin toss.
    "side_margin_min": SIDE_MARGIN,
}


@dataclass
class QCReport:
    """Outcome of :func:`assess`.

    Attributes
    ----------
    status : ``"ok"`` or ``"suspect"``.
    reasons : one sentence per failed check (empty when ``ok``).
    failed : the names of the failed checks (keys of :data:`DEFAULT_THRESHOLDS`, the two
        h bounds as ``"h_ratio"``, or ``"h_positive"``, ``"converged"``,
        ``"flipped_tets"``), in ``reasons`` order; a check failed by both sides (fetal
        and maternal area) is named twice.
    checks : the measured values (see :func:`measure`).
    thresholds : the thresholds they were judged by.
    """

    status: str
    reasons: list = field(default_factory=list)
    failed: list = field(default_factory=list)
    checks: dict = field(default_factory=dict)
    thresholds: dict = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        return self.status == "ok"

    def to_dict(self) -> dict:
        """JSON-ready copy (plain floats, ints, strings, lists, dicts, None)."""
        return {"status": self.status, "reasons": list(self.reasons),
                "failed": list(self.failed), "checks": _plain(self.checks),
                "thresholds": _plain(self.thresholds)}


def _plain(obj):
    if isinstance(obj, dict):
        return {str(k): _plain(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_plain(v) for v in obj]
    if isinstance(obj, (np.bool_, bool)):
        return bool(obj)
    if isinstance(obj, (np.integer,)):
        return int(obj)
    if isinstance(obj, (np.floating, float)):
        return float(obj)
    return obj


def boundary_template_distance(verts, labels, h, boundary_vertices, voxel_size):
    """Distance of every boundary vertex from where the template wants it (voxels).

    Parameters
    ----------
    verts : (N, 3) template coordinates (mm).
    labels : (N,) 1 fetal, 2 maternal, 3 rim (0: unlabelled).
    h : half height (mm), as fitted (may be negative on a broken result).
    boundary_vertices : (M,) indices of the boundary vertices.
    voxel_size : mm per voxel.

    Returns
    -------
    (M,) float: ``|z - h|`` fetal, ``|z + h|`` maternal, and for the rim (and any
    unlabelled boundary vertex) how far it lies outside the slab ``|z| <= |h|``.
    """
    z = np.asarray(verts, np.float64)[boundary_vertices, 2]
    lab = np.asarray(labels)[boundary_vertices]
    d = np.maximum(np.abs(z) - abs(h), 0.0)
    d = np.where(lab == FETAL, np.abs(z - h), d)
    d = np.where(lab == MATERNAL, np.abs(z + h), d)
    return d / float(voxel_size)


def label_shares(rest_verts, faces, labels):
    """Share of the boundary's rest area and of its vertices held by each label.

    Parameters
    ----------
    rest_verts : (N, 3) rest positions (mm).
    faces : (F, 3) boundary triangles.
    labels : (N,) vertex labels.

    Returns
    -------
    dict with ``{fetal,maternal,rim}_area_share`` and ``{...}_vertex_share`` (floats in
    [0, 1]) and ``unlabelled_boundary_vertices`` (boundary vertices labelled interior).
    """
    areas, _ = triangle_areas_normals(np.asarray(rest_verts, np.float64), faces)
    vert_area = np.zeros(len(rest_verts))
    np.add.at(vert_area, faces.ravel(), np.repeat(areas / 3.0, 3))
    bv = np.unique(faces)
    lab = np.asarray(labels)[bv]
    total = vert_area[bv].sum()
    out = {}
    for name, code in (("fetal", FETAL), ("maternal", MATERNAL), ("rim", RIM)):
        sel = lab == code
        out[f"{name}_area_share"] = float(vert_area[bv][sel].sum() / total)
        out[f"{name}_vertex_share"] = float(sel.mean())
    out["unlabelled_boundary_vertices"] = int((~np.isin(lab, (FETAL, MATERNAL, RIM))).sum())
    return out


def _distribution(d):
    if len(d) == 0:
        return {"median": float("nan"), "p95": float("nan"), "max": float("nan")}
    return {"median": float(np.median(d)), "p95": float(np.percentile(d, 95)),
            "max": float(d.max())}


def measure(result, *, voxel_size, h_edt_mm=None) -> dict:
    """Every quantity :func:`judge` looks at, measured on one result.

    Parameters
    ----------
    result : :class:`~torch_flatten.FlattenResult`.
    voxel_size : the ``voxel_size`` (mm) the result was solved with.
    h_edt_mm : the distance-transform estimate of ``h`` (mm), e.g.
        ``PreparedSubject.h``; without it the depth of the rest mesh
        (:func:`~torch_flatten.template.half_height_from_mesh`), the mesh analogue.

    Returns
    -------
    dict: ``h_mm``, ``h_reference_mm``, ``h_reference_source`` (``"distance
    transform"`` / ``"mesh depth"``), ``h_ratio``, ``distortion_above_min``,
    ``template_distance_all_vox`` (``median``, ``p95``, ``max`` over all boundary
    vertices), ``rim_outside_share`` (rim vertices more than one voxel outside the
    slab), the :func:`label_shares` keys, ``iterations``, ``converged``, ``stop_reason``,
    ``method``, ``flipped_tets`` (recounted), and from the side vote ``side_margin``,
    ``rim_width_vox`` (the rim half width the labelling ended at) and ``sides_swapped``
    (both None / False when the sides were given).
    """
    faces = _boundary_faces(np.asarray(result.tets))
    bv = np.unique(faces)
    d = boundary_template_distance(result.verts, result.labels, result.h, bv, voxel_size)
    rim = np.asarray(result.labels)[bv] == RIM
    if h_edt_mm is not None:
        h_ref, source = float(h_edt_mm), "distance transform"
    else:
        h_ref = half_height_from_mesh(np.asarray(result.rest_verts, np.float64),
                                      np.asarray(result.tets), faces)
        source = "mesh depth"
    sides = result.metrics.get("sides", {})
    checks = {
        "h_mm": float(result.h), "h_reference_mm": h_ref, "h_reference_source": source,
        "h_ratio": float(result.h) / h_ref if h_ref > 0 else float("nan"),
        "distortion_above_min": float(result.metrics["distortion_above_min"]),
        "template_distance_all_vox": _distribution(d),
        "rim_outside_share": float((d[rim] > 1.0).mean()) if rim.any() else 0.0,
        **label_shares(result.rest_verts, faces, result.labels),
        "iterations": int(result.iterations), "converged": bool(result.converged),
        "stop_reason": str(result.stop_reason),
        "method": str(result.metrics.get("method", "newton")),
        "flipped_tets": count_flipped(np.asarray(result.verts, np.float64),
                                      np.asarray(result.tets)),
        "side_margin": float(sides["margin"]) if "margin" in sides else None,
        "rim_width_vox": (float(sides["rim_width_mm"]) / float(voxel_size)
                          if "rim_width_mm" in sides else None),
        "sides_swapped": bool(sides.get("swapped", False)),
    }
    return checks


def _shares(value: float, limit: float) -> tuple[str, str]:
    """``value`` and ``limit`` as percentages with the fewest decimals (up to two) that
    tell them apart, so a reason never reads "78% (> 78%)"."""
    for digits in range(3):
        a, b = f"{value:.{digits}%}", f"{limit:.{digits}%}"
        if a != b:
            return a, b
    return a, b


def judge(checks: dict, thresholds: dict = DEFAULT_THRESHOLDS):
    """The checks that failed, with a sentence each.

    Parameters
    ----------
    checks : :func:`measure`'s dict.
    thresholds : :data:`DEFAULT_THRESHOLDS` or a copy with some values changed.

    Returns
    -------
    list of ``(name, reason)`` pairs, empty when everything passed.
    """
    t = {**DEFAULT_THRESHOLDS, **thresholds}
    c = checks
    out = []
    if not c["h_mm"] > 0:
        out.append(("h_positive", f"fitted h = {c['h_mm']:.2f} mm is not positive: the "
                                  "placenta came out upside down (fetal side below)"))
    ratio = c["h_ratio"]
    if not (t["h_ratio_min"] <= abs(ratio) <= t["h_ratio_max"]):
        out.append(("h_ratio", f"|h| = {abs(c['h_mm']):.2f} mm is {abs(ratio):.2f} x the "
                               f"{c['h_reference_source']} estimate "
                               f"{c['h_reference_mm']:.2f} mm (allowed "
                               f"{t['h_ratio_min']:g}-{t['h_ratio_max']:g})"))
    if not c["distortion_above_min"] <= t["distortion_above_min_max"]:
        out.append(("distortion_above_min",
                    f"distortion above minimum {c['distortion_above_min']:.3f} > "
                    f"{t['distortion_above_min_max']:g}"))
    td = c["template_distance_all_vox"]
    for stat in ("median", "p95"):
        key = f"template_distance_{stat}_vox_max"
        if not td[stat] <= t[key]:
            out.append((key, f"template distance over all boundary vertices: {stat} "
                             f"{td[stat]:.2f} voxels > {t[key]:g}"))
    if not c["rim_outside_share"] <= t["rim_outside_share_max"]:
        got, lim = _shares(c["rim_outside_share"], t["rim_outside_share_max"])
        out.append(("rim_outside_share_max",
                    f"{got} of the rim lies more than a voxel outside the planes (> {lim})"))
    if not c["rim_area_share"] <= t["rim_area_share_max"]:
        got, lim = _shares(c["rim_area_share"], t["rim_area_share_max"])
        out.append(("rim_area_share_max", f"the rim holds {got} of the boundary area "
                                          f"(> {lim})"))
    if not c["rim_vertex_share"] <= t["rim_vertex_share_max"]:
        got, lim = _shares(c["rim_vertex_share"], t["rim_vertex_share_max"])
        out.append(("rim_vertex_share_max",
                    f"the rim holds {got} of the boundary vertices (> {lim})"))
    width = c.get("rim_width_vox")
    if width is not None and not width <= t["rim_width_vox_max"]:
        out.append(("rim_width_vox_max", f"the labelling widened the rim to {width:.1f} "
                                         f"voxels (> {t['rim_width_vox_max']:g}) to keep "
                                         "each side in one piece"))
    for side in ("fetal", "maternal"):
        share = c[f"{side}_area_share"]
        if not share >= t["side_area_share_min"]:
            out.append(("side_area_share_min", f"the {side} side holds only {share:.1%} of "
                                               f"the boundary area (< "
                                               f"{t['side_area_share_min']:.0%})"))
    cap = t["iterations_max"].get(c.get("method", "newton"))
    if cap is not None and not c["iterations"] <= cap:
        out.append(("iterations_max", f"{c['iterations']} solver iterations "
                                      f"({c.get('method', 'newton')}: > {cap})"))
    if not c["converged"]:
        out.append(("converged", f"the solver did not converge (stopped by "
                                 f"{c['stop_reason']})"))
    if c["flipped_tets"] != 0:
        out.append(("flipped_tets", f"{c['flipped_tets']} inverted tets"))
    margin = c.get("side_margin")
    if margin is not None and not c.get("sides_swapped") and margin < t["side_margin_min"]:
        out.append(("side_margin_min", f"the fetal/maternal vote is ambiguous (margin "
                                       f"{margin:.2f} < {t['side_margin_min']:g}): check "
                                       "the side preview"))
    return out


def assess(result, *, voxel_size, h_edt_mm=None, thresholds=DEFAULT_THRESHOLDS) -> QCReport:
    """Quality control of one flattening.

    Parameters
    ----------
    result : :class:`~torch_flatten.FlattenResult` (``flatten_mesh`` or one entry of
        ``flatten_batch``).
    voxel_size : the ``voxel_size`` (mm) it was solved with (template distances are in
        voxels of this size).
    h_edt_mm : distance-transform estimate of ``h`` (mm); default: the rest mesh's depth.
    thresholds : dict overriding some of :data:`DEFAULT_THRESHOLDS`.

    Returns
    -------
    QCReport: ``"ok"`` when every check passed, else ``"suspect"`` with the reasons.
    """
    t = {**DEFAULT_THRESHOLDS, **thresholds}
    checks = measure(result, voxel_size=voxel_size, h_edt_mm=h_edt_mm)
    failed = judge(checks, t)
    return QCReport(status="suspect" if failed else "ok", reasons=[r for _, r in failed],
                    failed=[n for n, _ in failed], checks=checks, thresholds=t)
