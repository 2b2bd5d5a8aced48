"""The evaluation: ground-truth comparisons, the 2D baseline, and a small mesh-level run
whose table is checked against the targets of issue 5."""
from __future__ import annotations

import importlib.util
import os

import numpy as np
import pytest

from torch_flatten import baseline2d as B
from torch_flatten import evaluation as ev
from torch_flatten import phantoms as P

# The script itself, for its cohort driver (run, summarize, tables, figures); the
# ground-truth metrics live in torch_flatten.evaluation.
_HERE = os.path.dirname(os.path.abspath(__file__))
_spec = importlib.util.spec_from_file_location(
    "evaluate_script", os.path.join(_HERE, "..", "scripts", "evaluate.py"))
E = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(E)


def test_similarity_2d_recovers_similarity_with_reflection():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(200, 2)) * [30, 10]
    th = 0.7
    r = np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]]) @ np.diag([1, -1])
    y = 1.3 * x @ r.T + [4.0, -2.0]
    s, rr, t, al = ev.similarity_2d(x, y)
    assert abs(s - 1.3) < 1e-9 and np.allclose(rr, r) and np.allclose(al, y)
    err = ev.inplane_error(x, y + rng.normal(scale=0.3, size=y.shape), voxel=3.0)
    assert err["reflected"] and err["median"] < 0.2


def test_similarity_2d_without_reflection_keeps_a_rotation():
    rng = np.random.default_rng(1)
    x = rng.normal(size=(100, 2)) * [20, 5]
    y = x * [1.0, -1.0]                               # a mirror image
    _, r, _, al = ev.similarity_2d(x, y, reflection=False)
    assert np.linalg.det(r) == pytest.approx(1.0)
    assert np.abs(al - y).max() > 1.0                 # a rotation cannot undo the mirror
    _, r, _, al = ev.similarity_2d(x, y)
    assert np.linalg.det(r) == pytest.approx(-1.0) and np.allclose(al, y)


def test_volume_weights_by_hand():
    unit = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1.0]])
    rest = np.concatenate([unit, 2 * unit + 5])       # volumes 1/6 and 8/6
    tets = np.array([[0, 1, 2, 3], [4, 6, 5, 7]])     # the second one wound backwards
    np.testing.assert_allclose(ev.volume_weights(rest, tets), [1 / 9, 8 / 9])


def test_side_label_accuracy_ignores_rims():
    pred = np.array([1, 1, 2, 3, 3, 0, 2])
    true = np.array([1, 2, 2, 1, 3, 0, 3])
    out = ev.side_label_accuracy(pred, true)
    assert out["n"] == 3 and out["accuracy"] == pytest.approx(2 / 3)
    assert out["true_side_in_rim"] == pytest.approx(1 / 4)


def test_slice_is_conforming_and_has_the_right_area():
    ph = P.Phantom(shape="flat", semi_axes=(60.0, 40.0), t_center=9.0, t_rim=9.0)
    verts, tets, truth = P.phantom_mesh(ph, spacing=5.0, layers=3, scanner=False)
    pf, pr, tris = B.slice_tet_mesh(verts, verts, tets, 1.0)
    np.testing.assert_allclose(pf, pr)
    a = B._tri_areas(pf[:, :2], tris)
    assert (a > 0).all()
    # Cell footprint area (cells with centre inside the ellipse).
    xs = np.arange(-12, 12) * 5.0 + 2.5
    ys = np.arange(-8, 8) * 5.0 + 2.5
    n_cells = ((xs[:, None] / 60) ** 2 + (ys[None, :] / 40) ** 2 <= 1).sum()
    assert a.sum() == pytest.approx(25.0 * n_cells, rel=1e-9)
    e = np.sort(np.concatenate([tris[:, [0, 1]], tris[:, [1, 2]], tris[:, [2, 0]]]), 1)
    _, counts = np.unique(e, axis=0, return_counts=True)
    assert counts.max() == 2
    loops = B.boundary_loop(tris)
    assert len(loops) == 1


def test_harmonic_disc_map_of_a_disc_is_near_identity():
    # A flat round disc is its own harmonic parameterisation (up to discretisation).
    from scipy.spatial import Delaunay
    pts = [np.zeros((1, 2))]
    for k in range(1, 11):
        th = np.linspace(0, 2 * np.pi, 6 * k, endpoint=False) + 0.1 * k
        pts.append(3.0 * k * np.stack([np.cos(th), np.sin(th)], 1))
    p2 = np.concatenate(pts)
    tris = Delaunay(p2).simplices.astype(np.int64)
    a = B._tri_areas(p2, tris)
    tris[a < 0] = tris[a < 0][:, [0, 2, 1]]
    pf = np.column_stack([p2, np.zeros(len(p2))])
    loop = B.boundary_loop(tris)[0]
    assert len(loop) == 60
    uv = B.harmonic_disc_map(pf, tris, loop, int(np.argmax(pf[loop, 1])))
    assert np.allclose(np.linalg.norm(uv[loop], axis=1), 1.0)
    assert uv[loop][np.argmax(pf[loop, 1]), 1] == pytest.approx(1.0)
    # Identity up to the small rotation that puts the corresponding point on the pole.
    np.testing.assert_allclose(np.linalg.norm(uv, axis=1), np.linalg.norm(p2, axis=1) / 30.0,
                               atol=0.01)
    d = B.surface_distortion(pf, uv, tris)
    assert d["areal"] < 0.05 and d["metric"] < 0.05 and d["flipped"] == 0


@pytest.mark.slow
def test_baseline_comparison_on_the_true_map():
    # With the true flattening, the volumetric map is exact on a flat placenta (0) and the
    # fixed-boundary disc maps are not; on a bowl both distort, the disc maps more.
    for shape in ("flat", "bowl"):
        ph = P.make_phantom(shape, seed=5)
        verts, tets, truth = P.phantom_mesh(ph, spacing=8.0, layers=2)
        out = B.compare_2d_baseline(truth["flat"], verts, tets, 3.0)
        assert out["n_surfaces"] >= 5 and out["n_skipped"] == 0
        assert out["baseline_areal"] > out["volumetric_areal"]
        assert out["baseline_metric"] > out["volumetric_metric"]
        if shape == "flat":
            assert out["volumetric_areal"] < 1e-9 and out["volumetric_metric"] < 1e-9


# ---- a small evaluation run against the targets ----------------------------------------
@pytest.fixture(scope="module")
def small_run():
    import torch
    torch.set_num_threads(2)
    specs = [(f"t_{s}", P.make_phantom(s, seed=100 + i)) for i, s in
             enumerate(("bowl", "wrap", "fold"))]
    rows, per = [], []
    for sid, ph in specs:
        r, p = E.evaluate_mesh_subject(sid, ph, spacing=10.0, layers=2)
        rows.append(r)
        per.append(p)
    return rows, per, E.summarize(rows)


@pytest.mark.slow          # whole evaluation runs (meshing, solves, figures)
def test_small_run_table_and_figures(small_run, tmp_path):
    rows, per, s = small_run
    assert s["n_subjects"] == 3 and set(s["families"]) == {"bowl", "wrap", "fold"}
    text = E.write_table(str(tmp_path), s, "mesh")
    assert "template distance" in text and "## Targets" in text
    E.write_subjects(str(tmp_path), rows)
    E.plot_distortions(str(tmp_path), rows, per)
    E.plot_baseline(str(tmp_path), rows)
    for f in ("table.md", "table.csv", "subjects.csv", "distortions.png", "baseline.png"):
        assert os.path.getsize(tmp_path / f) > 0


@pytest.mark.slow          # whole evaluation runs (meshing, solves, figures)
def test_small_run_meets_solver_independent_targets(small_run):
    """Targets that depend on labelling and injectivity (not on solver convergence)."""
    rows, _, s = small_run
    t = s["targets"]
    assert t["no flipped tets (all subjects)"]["met"]
    for f in ("bowl", "wrap", "fold"):
        assert t[f"side labels >= 95 % correct ({f}, worst subject)"]["met"], f
    assert t["volumetric beats 2D baseline (areal, every subject)"]["met"]
    assert t["volumetric beats 2D baseline (metric, every subject)"]["met"]


@pytest.mark.slow          # whole evaluation runs (meshing, solves, figures)
def test_small_run_meets_accuracy_targets(small_run):
    _, _, s = small_run
    t = s["targets"]
    for k in ("every subject's template distance median <= 0.30 vox",
              "distortion above minimum median <= 3.9 %",
              "in-plane error median <= 1 vox (bowl)",
              "in-plane error median <= 1 vox (wrap)"):
        assert t[k]["met"], (k, t[k]["measured"])
    assert s["converged"] == s["n_subjects"]


@pytest.mark.slow
@pytest.mark.parametrize("shape", ["bowl", "wrap", "fold"])
def test_constant_thickness_meets_paper_template_distance(shape):
    # On the uneven phantoms the lam = 1 optimum sits at ~0.13 voxel (a thickness
    # trade-off, docs/evaluation.md); with constant thickness the template is reachable
    # and the paper's median of 0.09 voxel must be met.
    from torch_flatten import flatten_mesh
    ph = P.make_phantom(shape, seed=1, t_center=11.0, t_rim=11.0, thick_offset=(0.0, 0.0))
    v, t, _ = P.phantom_mesh(ph, spacing=9.0, layers=2)
    r = flatten_mesh(v, t, voxel_size=3.0)
    assert r.converged and r.metrics["flipped_tets"] == 0
    assert r.metrics["template_distance_vox"]["median"] <= 0.09
    assert r.metrics["distortion_above_min"] < 0.039


@pytest.mark.slow          # whole evaluation runs (meshing, solves, figures)
def test_cli_quick_run(tmp_path):
    s = E.run(E.parse_args(["--n", "2", "--spacing", "12", "--out", str(tmp_path),
                            "--no-sweep", "--max-iter", "50"]))
    assert s["n_subjects"] == 2 and not s["failed"]
    for f in ("table.md", "table.csv", "subjects.csv", "summary.json"):
        assert (tmp_path / f).exists()


@pytest.mark.slow          # whole evaluation runs (meshing, solves, figures)
def test_pipeline_mode_one_demo_subject(tmp_path):
    """NIfTI phantom -> flatten_subject -> voxel-level truth comparisons."""
    pytest.importorskip("pytetwild")
    try:
        import torch_flatten.pipeline  # noqa: F401
    except ImportError as exc:  # pragma: no cover - pipeline not installed
        pytest.skip(f"pipeline unavailable: {exc}")
    ph = P.make_phantom("wrap", seed=7, scale=0.55)
    paths = P.write_phantom(ph, tmp_path / "in", "w1", frames=2)
    row, per = E.evaluate_pipeline_subject("w1", paths["seg"], paths["image"], paths["truth"],
                                           str(tmp_path / "out"), target_tets=3000)
    assert row["flipped_tets"] == 0 and row["side_accuracy"] >= 0.95
    assert row["inplane_error_median"] < 1.0
    assert row["texture_corr_inner"] > 0.8 and row["texture_corr_input"] > 0.8
    assert row["baseline_areal"] > row["volumetric_areal"]
    assert len(per["w"]) == row["n_tets"]
