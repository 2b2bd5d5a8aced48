"""float32 through the whole image pipeline: the ``--dtype`` option of both command lines
(validated, recorded in metrics.json and in the cohort's options hash, so float32 and
float64 results never pass for each other), and a slow end-to-end check on a hard image
phantom family against the float64 solve and the phantom's true sides."""
from __future__ import annotations

import json
import os

import numpy as np
import pytest
import torch

from torch_flatten import cohort_cache as cache
from torch_flatten.cli import build_parser, main
from torch_flatten.cmdline import cohort as cohort_cli
from torch_flatten.errors import ArgumentError


# ---- the option ---------------------------------------------------------------------

def test_solver_dtype_accepts_names_and_torch_dtypes_only():
    assert cache.solver_dtype("float32") is torch.float32
    assert cache.solver_dtype("float64") is torch.float64
    assert cache.solver_dtype(torch.float32) is torch.float32
    for bad in ("float16", "double", "torch.float32", torch.float16, torch.int64, None, 32):
        with pytest.raises(ArgumentError) as ei:
            cache.solver_dtype(bad, "--dtype")
        assert ei.value.name == "--dtype" and "float32, float64" in ei.value.problem


def test_cohort_options_hash_separates_precisions():
    f64 = cache.CohortOptions()
    f32 = cache.CohortOptions(solver_options={"dtype": "float32"})
    assert (f64.dtype, f32.dtype) == ("float64", "float32")
    assert f64.result_hash() != f32.result_hash()
    assert f32.result_key()["dtype"] == "float32" and f64.result_key()["dtype"] == "float64"
    # The name and the torch dtype are one option; float64 spelled out is the default.
    assert cache.CohortOptions(solver_options={"dtype": torch.float32}).result_hash() \
        == f32.result_hash()
    assert cache.CohortOptions(solver_options={"dtype": "float64"}).result_hash() \
        == f64.result_hash()
    # Stored as the torch dtype that flatten_batch takes, and JSON-serialisable in the key.
    assert f32.solver_options["dtype"] is torch.float32
    json.dumps(f32.result_key())
    with pytest.raises(ArgumentError, match=r"solver_options\['dtype'\]"):
        cache.CohortOptions(solver_options={"dtype": "half"})


def _fake_result(folder, options, hashes):
    """A complete-looking subject folder written under ``options``."""
    from torch_flatten.pipeline import OUTPUT_FILES
    os.makedirs(folder)
    for name in OUTPUT_FILES:
        with open(os.path.join(folder, name), "w") as fh:
            fh.write("x")
    with open(os.path.join(folder, "metrics.json"), "w") as fh:
        json.dump({"cohort": cache.cohort_record(hashes, options)}, fh)


def test_resume_never_takes_a_float64_result_for_float32(tmp_path):
    hashes = {"input": "i", "seg": "s", "image": None}
    f64 = cache.CohortOptions()
    f32 = cache.CohortOptions(solver_options={"dtype": "float32"})
    _fake_result(tmp_path / "a", f64, hashes)
    assert cache.subject_status(str(tmp_path / "a"), hashes, f64)[:2] == (True, "done")
    assert cache.subject_status(str(tmp_path / "a"), hashes, f32)[:2] == (False,
                                                                         "options changed")
    _fake_result(tmp_path / "b", f32, hashes)
    assert cache.subject_status(str(tmp_path / "b"), hashes, f32)[0]
    assert not cache.subject_status(str(tmp_path / "b"), hashes, f64)[0]


def test_cohort_command_line_dtype(capsys):
    p = cohort_cli.build_parser()
    assert cohort_cli._options(p.parse_args([])).dtype == "float64"
    opts = cohort_cli._options(p.parse_args(["--dtype", "float32"]))
    assert opts.dtype == "float32" and opts.solver_options["dtype"] is torch.float32
    assert cohort_cli.main(["--dtype", "float16", "--quiet"]) == cohort_cli.EXIT_USAGE
    err = capsys.readouterr().err
    assert "--dtype" in err and "float16" in err


def test_torch_flatten_dtype_option_is_validated(capsys):
    assert build_parser().parse_args(["s.nii.gz", "--out", "o"]).dtype == "float64"
    assert build_parser().parse_args(["s.nii.gz", "--out", "o", "--dtype", "float32"]
                                     ).dtype == "float32"
    with pytest.raises(SystemExit) as ei:
        main(["s.nii.gz", "--out", "o", "--dtype", "bf16"])
    assert ei.value.code == 2
    err = capsys.readouterr().err
    assert "--dtype" in err and "bf16" in err


def test_torch_flatten_passes_the_dtype_to_the_solver(monkeypatch):
    from torch_flatten import pipeline
    from torch_flatten.errors import InputError
    seen = []

    def fake(*args, **kw):
        seen.append(kw["solver_options"])
        raise InputError("s.nii.gz", "stop here")
    monkeypatch.setattr(pipeline, "flatten_subject", fake)
    assert main(["s.nii.gz", "--out", "o", "--dtype", "float32", "--quiet"]) == 2
    assert main(["s.nii.gz", "--out", "o", "--quiet"]) == 2
    assert [o["dtype"] for o in seen] == [torch.float32, torch.float64]


def test_metrics_record_the_solver_dtype_and_float32_is_deterministic():
    import torch_flatten as tf
    from torch_flatten import phantoms as P
    v, t, _ = P.phantom_mesh(P.make_phantom("flat", 0, scale=0.3), spacing=8.0, layers=1)
    r32 = tf.flatten_mesh(v, t, voxel_size=3.0, dtype=torch.float32, max_iter=3)
    again = tf.flatten_mesh(v, t, voxel_size=3.0, dtype=torch.float32, max_iter=3)
    r64 = tf.flatten_mesh(v, t, voxel_size=3.0, max_iter=3)
    assert (r32.metrics["dtype"], r64.metrics["dtype"]) == ("float32", "float64")
    assert np.array_equal(r32.verts, again.verts) and r32.h == again.h
    assert r32.metrics["energy"] == again.metrics["energy"]


# ---- what a float32 solve can resolve ------------------------------------------------

def _solved_energy(monkeypatch, family="bilobed", spacing=8.0):
    """(float64 FlattenEnergy, its float32 copy, the float64 solution x) of a family mesh
    solved by flatten_mesh (the energy captured from the solver's own run)."""
    import dataclasses

    import torch_flatten as tf
    from torch_flatten import flatten as fl
    from torch_flatten import phantoms as P
    got = {}
    run = fl._run

    def spy(energy, x0, **kw):
        out = run(energy, x0, **kw)
        got["energy"], got["x"] = energy, out[0]
        return out
    monkeypatch.setattr(fl, "_run", spy)
    v, t, _ = P.phantom_mesh(P.make_family(family, 0), spacing=spacing, layers=2)
    r = tf.flatten_mesh(v, t, voxel_size=3.0)
    assert r.converged
    e64 = got["energy"]
    e32 = dataclasses.replace(e64, **{
        f.name: getattr(e64, f.name).float() for f in dataclasses.fields(e64)
        if isinstance(getattr(e64, f.name), torch.Tensor)
        and getattr(e64, f.name).dtype == torch.float64})
    return e64, e32, got["x"]


def test_float32_gradient_rounding_floor_is_far_below_the_tolerance(monkeypatch):
    """The tolerance means the same in float32: at the float64 minimum, the float32
    gradient differs from the float64 one by far less than tol = 1e-4 (docs/solver.md)."""
    e64, e32, x = _solved_energy(monkeypatch)
    g64 = e64.energy_and_grad(x)[1]
    g32 = e32.energy_and_grad(x.float())[1]
    assert g32.dtype == torch.float32
    floor = float((g32.double() - g64).norm())
    assert 0 < floor < 1e-6, floor                   # 1 % of tol; measured ~3e-8
    assert float(g64.norm()) < 1e-4


def test_float32_line_search_reference_is_the_float64_sum(monkeypatch):
    """energy_and_grad's energy (the Armijo reference) and energy(x) (the line search's
    trial energies) are one float64 sum in float32 too: they agree far below the float32
    rounding of E (4.8e-7 at E = 6), at several points near the minimum."""
    e64, e32, x = _solved_energy(monkeypatch)
    gen = torch.Generator().manual_seed(0)
    for _ in range(5):
        y = (x + 1e-3 * torch.randn(x.shape, generator=gen, dtype=x.dtype)).float()
        ref, _ = e32.energy_and_grad(y)
        trial = e32(y)
        assert ref.dtype == torch.float64 and trial.dtype == torch.float64
        assert abs(float(ref - trial)) < 1e-10, float(ref - trial)
        # and both are the float64 energy of that point to float32 rounding of the terms
        assert abs(float(trial - e64(y.double()))) < 1e-5


# ---- the whole pipeline in float32 ---------------------------------------------------

# Small meshes keep the two solves per family within seconds (about 6 s of CPU each).
# Spur and bridge are the families that take the most Newton iterations (12-15 here,
# 21-39 at the pipeline's 6,500 tets), in both precisions.
PIPELINE_TETS = 1500


@pytest.mark.slow
@pytest.mark.parametrize("family", ["spur", "bridge"])
def test_float32_pipeline_converges_like_float64_on_a_hard_family(tmp_path, family):
    """NIfTI -> mask -> mesh -> sides -> solve -> resample -> outputs in float32: the
    solve reaches the float64 tolerance within twice the float64 iterations on the same
    mesh, at the float64 energy, injective (recounted here), with the true sides."""
    import torch_flatten as tf
    from torch_flatten import phantoms as P
    from torch_flatten.evaluation import boundary_side_accuracy
    from torch_flatten.mesh import tet_signed_volumes
    from torch_flatten.pipeline import flatten_subject, prepare_subject

    ph = P.make_family(family, 0)
    files = P.write_phantom(ph, str(tmp_path / "in"), family, surroundings=True)
    # float64 reference on the pipeline's own mesh (the lattice mesher is deterministic).
    prep = prepare_subject(files["seg"], files["image"], target_tets=PIPELINE_TETS)
    inp = prep.solver_input()
    r64 = tf.flatten_mesh(inp["verts"], inp["tets"], h_init=inp["h_init"],
                          voxel_size=inp["voxel_size"], rim_vertices=inp["rim_vertices"])
    out = flatten_subject(files["seg"], files["image"], str(tmp_path / "out"),
                          target_tets=PIPELINE_TETS, preview=False,
                          solver_options={"dtype": torch.float32})
    r32, m = out["result"], out["metrics"]
    assert np.array_equal(r32.tets, r64.tets)          # the same mesh, solved twice
    assert r64.converged and r64.grad_norm < 1e-4
    assert r32.converged and r32.grad_norm < 1e-4, (r32.stop_reason, r32.grad_norm)
    assert r32.iterations <= 2 * r64.iterations, (r32.iterations, r64.iterations)
    assert abs(r32.metrics["energy"] - r64.metrics["energy"]) < 1e-5 * r64.metrics["energy"]
    assert m["flipped_tets"] == 0 and tet_signed_volumes(r32.verts, r32.tets).min() > 0
    acc, n = boundary_side_accuracy(ph, ph.rasterize(), r32.rest_verts, r32.tets, r32.labels)
    assert n > 100 and acc >= 0.98, (acc, n)
    assert m["status"] == "ok", m["qc"]["reasons"]
    with open(tmp_path / "out" / "metrics.json") as fh:
        assert json.load(fh)["dtype"] == "float32"
