"""Quality control (torch_flatten.qc): good phantoms pass, broken results are suspect."""
from __future__ import annotations

import dataclasses
import importlib.util
import json
import os
import re

import numpy as np
import pytest

from torch_flatten import flatten_mesh, qc
from torch_flatten.mesh import boundary_faces, tet_signed_volumes
from torch_flatten.phantoms import phantom_mesh
from torch_flatten.template import FETAL, MATERNAL, RIM

_HERE = os.path.dirname(os.path.abspath(__file__))
_spec = importlib.util.spec_from_file_location(
    "measure_qc_script", os.path.join(_HERE, "..", "scripts", "measure_qc.py"))
M = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(M)

VOXEL = 3.0


@pytest.fixture(scope="module")
def bowl():
    """A full-size bowl phantom (10 mm grid, ~2,500 tets) and its flattening."""
    verts, tets, truth = phantom_mesh("bowl", seed=0, spacing=10.0)
    return verts, tets, flatten_mesh(verts, tets, voxel_size=VOXEL)


def test_good_phantom_is_ok_and_serialisable(bowl):
    rep = qc.assess(bowl[2], voxel_size=VOXEL)
    assert rep.status == "ok" and rep.ok, rep.reasons
    assert rep.reasons == [] and rep.failed == []
    d = json.loads(json.dumps(rep.to_dict()))
    assert d["status"] == "ok"
    assert set(d["thresholds"]) == set(qc.DEFAULT_THRESHOLDS)
    assert d["checks"]["flipped_tets"] == 0
    assert d["checks"]["h_reference_source"] == "mesh depth"
    # Every boundary vertex is counted: fetal + maternal + rim shares add up to 1.
    c = d["checks"]
    assert c["fetal_area_share"] + c["maternal_area_share"] + c["rim_area_share"] == \
        pytest.approx(1.0)


def test_upside_down_map_fails_on_h_alone(bowl):
    """The same map turned over about x (orientation kept, fetal side on the lower
    plane, h < 0): only the sign of h can tell, and it does."""
    good = bowl[2]
    turned = dataclasses.replace(good, verts=good.verts * np.array([1.0, -1.0, -1.0]),
                                 h=-good.h)
    rep = qc.assess(turned, voxel_size=VOXEL)
    assert rep.status == "suspect"
    assert rep.failed == ["h_positive"]
    base = qc.assess(good, voxel_size=VOXEL).checks
    assert rep.checks["template_distance_all_vox"] == pytest.approx(
        base["template_distance_all_vox"])


def test_h_far_from_distance_transform_estimate(bowl):
    good = bowl[2]
    rep = qc.assess(good, voxel_size=VOXEL, h_edt_mm=3.0 * good.h)
    assert rep.failed == ["h_ratio"]
    assert rep.checks["h_reference_source"] == "distance transform"
    assert rep.checks["h_ratio"] == pytest.approx(1.0 / 3.0)
    assert qc.assess(good, voxel_size=VOXEL, h_edt_mm=good.h).ok


def test_boundary_template_distance_counts_the_rim():
    h, vox = 6.0, 2.0
    verts = np.array([[0, 0, 6.3], [0, 0, -6.0], [0, 0, 3.0], [0, 0, 10.0], [0, 0, -7.0],
                      [0, 0, 99.0]])
    labels = np.array([FETAL, MATERNAL, RIM, RIM, RIM, 0])
    d = qc.boundary_template_distance(verts, labels, h, np.arange(5), vox)
    # fetal |6.3 - 6|, maternal 0, rim inside the slab 0, rim 4 and 1 mm outside it;
    # vertex 5 is not on the boundary list and is not measured.
    np.testing.assert_allclose(d, [0.15, 0.0, 0.0, 2.0, 0.5])


def test_label_shares_on_a_cube():
    """Cube split into 6 Kuhn tets: the top 4 corners hold the top face and half of
    each side face, 3 of the area 6, whatever the diagonals."""
    corners = np.array([[i, j, k] for i in (0, 1) for j in (0, 1) for k in (0, 1)], float)
    tets = np.array([[0, 1, 3, 7], [0, 1, 5, 7], [0, 2, 3, 7], [0, 2, 6, 7], [0, 4, 5, 7],
                     [0, 4, 6, 7]])
    neg = tet_signed_volumes(corners, tets) < 0          # wind every tet positively
    tets[neg, 2], tets[neg, 3] = tets[neg, 3].copy(), tets[neg, 2].copy()
    faces = boundary_faces(tets)
    labels = np.where(corners[:, 2] == 1, FETAL, MATERNAL)
    s = qc.label_shares(corners, faces, labels)
    assert s["fetal_area_share"] == pytest.approx(0.5)
    assert s["maternal_area_share"] == pytest.approx(0.5)
    assert s["rim_area_share"] == 0.0 and s["rim_vertex_share"] == 0.0
    labels[0] = 0                                  # a boundary vertex left unlabelled
    assert qc.label_shares(corners, faces, labels)["unlabelled_boundary_vertices"] == 1


# One value just past each threshold (the good bowl's checks otherwise), and the name
# of the check that must fail alone.
_PAST = [
    ({"h_mm": -1.0, "h_ratio": -1.0}, "h_positive"),
    ({"h_ratio": qc.DEFAULT_THRESHOLDS["h_ratio_max"] * 1.01}, "h_ratio"),
    ({"h_ratio": qc.DEFAULT_THRESHOLDS["h_ratio_min"] * 0.99}, "h_ratio"),
    ({"distortion_above_min": qc.DEFAULT_THRESHOLDS["distortion_above_min_max"] * 1.01},
     "distortion_above_min"),
    ({"template_distance_all_vox": {"median": 0.1, "p95": 4.2, "max": 5.0}},
     "template_distance_p95_vox_max"),
    ({"template_distance_all_vox": {"median": 0.6, "p95": 1.0, "max": 2.0}},
     "template_distance_median_vox_max"),
    ({"rim_outside_share": qc.DEFAULT_THRESHOLDS["rim_outside_share_max"] + 0.01},
     "rim_outside_share_max"),
    ({"rim_width_vox": 7.5}, "rim_width_vox_max"),
    ({"rim_area_share": qc.DEFAULT_THRESHOLDS["rim_area_share_max"] + 0.01},
     "rim_area_share_max"),
    ({"rim_vertex_share": qc.DEFAULT_THRESHOLDS["rim_vertex_share_max"] + 0.01},
     "rim_vertex_share_max"),
    ({"maternal_area_share": qc.DEFAULT_THRESHOLDS["side_area_share_min"] - 0.01},
     "side_area_share_min"),
    ({"iterations": qc.DEFAULT_THRESHOLDS["iterations_max"]["newton"] + 1}, "iterations_max"),
    ({"converged": False, "stop_reason": "max_iter"}, "converged"),
    ({"flipped_tets": 3}, "flipped_tets"),
    ({"side_margin": qc.DEFAULT_THRESHOLDS["side_margin_min"] - 0.01}, "side_margin_min"),
]


@pytest.mark.parametrize("change, name", _PAST, ids=[n for _, n in _PAST])
def test_each_check_fails_alone_past_its_threshold(bowl, change, name):
    base = qc.measure(bowl[2], voxel_size=VOXEL)
    assert qc.judge(base) == []
    failed = qc.judge({**base, **change})
    assert [n for n, _ in failed] == [name]
    assert all(isinstance(r, str) and r for _, r in failed)


@pytest.mark.parametrize("key", ["rim_vertex_share", "rim_area_share", "rim_outside_share"])
def test_a_share_just_past_its_limit_reads_apart_from_it(bowl, key):
    # 0.7805 against 0.78 printed to whole percents would read "78% (> 78%)".
    base = qc.measure(bowl[2], voxel_size=VOXEL)
    limit = qc.DEFAULT_THRESHOLDS[key + "_max"]
    (_, reason), = qc.judge({**base, key: limit + 0.0005})
    shown = re.findall(r"(\d+(?:\.\d+)?)%", reason)
    assert len(shown) == 2 and float(shown[0]) > float(shown[1])
    assert float(shown[1]) == pytest.approx(100 * limit)
    (_, reason), = qc.judge({**base, key: limit + 0.05})
    assert re.findall(r"(\d+(?:\.\d+)?)%", reason) == [f"{100 * (limit + 0.05):.0f}",
                                                         f"{100 * limit:.0f}"]


def test_iteration_cap_depends_on_the_method(bowl):
    base = qc.measure(bowl[2], voxel_size=VOXEL)
    assert qc.judge({**base, "method": "gd", "iterations": 5000}) == []
    assert [n for n, _ in qc.judge({**base, "method": "lbfgs", "iterations": 301})] == \
        ["iterations_max"]


def test_ambiguous_vote_is_forgiven_once_swapped_by_hand(bowl):
    base = qc.measure(bowl[2], voxel_size=VOXEL)
    assert qc.judge({**base, "side_margin": 0.0, "sides_swapped": True}) == []
    assert qc.judge({**base, "side_margin": None}) == []      # sides given: no vote


def test_thresholds_can_be_overridden(bowl):
    rep = qc.assess(bowl[2], voxel_size=VOXEL, thresholds={"iterations_max": {"newton": 1}})
    assert rep.failed == ["iterations_max"]
    assert rep.thresholds["iterations_max"] == {"newton": 1}
    assert rep.thresholds["rim_area_share_max"] == qc.DEFAULT_THRESHOLDS["rim_area_share_max"]


@pytest.mark.slow
@pytest.mark.parametrize("case, expect", [("h_far_high", "h_ratio"),
                                          ("rim_80", "rim_area_share_max"),
                                          ("spur_as_fetal", "side_area_share_min"),
                                          ("upside_down_start", "h_positive"),
                                          ("not_converged", "converged")])
def test_broken_solves_are_suspect(bowl, case, expect):
    verts, tets, _ = bowl
    lab, mesh = M.auto_labels(verts, tets)
    h_ref = M.half_height_from_mesh(mesh.verts, mesh.tets, mesh.boundary_faces)
    kw = {"h_far_high": {"h": 3.0 * h_ref},
          "rim_80": {"labels": M.widen_rim(verts, tets, lab, 0.80)},
          "spur_as_fetal": {"labels": M.spur_as_fetal(verts, tets, lab)},
          "not_converged": {"max_iter": 2}}.get(case, {})
    if case == "upside_down_start":
        with M.upside_down_start():
            r = flatten_mesh(verts, tets, voxel_size=VOXEL)
    else:
        r = flatten_mesh(verts, tets, voxel_size=VOXEL, **kw)
    rep = qc.assess(r, voxel_size=VOXEL)
    assert rep.status == "suspect"
    assert expect in rep.failed, rep.reasons
