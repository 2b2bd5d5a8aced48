"""Argument validation at the public solver API: flatten_mesh, flatten_batch, relax,
FlipFreeGD.  Every bad value is an ArgumentError naming the argument and the allowed
range, raised before any solving."""
import math

import numpy as np
import pytest
import torch

import torch_flatten as tf
from torch_flatten import flatten as fl
from torch_flatten.errors import ArgumentError, MeshError
from torch_flatten.phantoms import curved_slab_mesh

SMALL = dict(semi_axes=(20.0, 15.0), half_thickness=5.0, spacing=5.0, layers=2, radius=60.0)


@pytest.fixture(scope="module")
def slab():
    return curved_slab_mesh(shape="bowl", **SMALL)


def _raises(name, match, fn, *a, **kw):
    with pytest.raises(ArgumentError, match=match) as info:
        fn(*a, **kw)
    assert info.value.name == name
    return info.value


NAN, INF = float("nan"), float("inf")


@pytest.mark.parametrize("kw,name,match", [
    ({"lam": -1}, "lam", r"finite number > 0, got -1"),
    ({"lam": 0}, "lam", r"> 0"),
    ({"lam": NAN}, "lam", r"> 0, got nan"),
    ({"lam": "1"}, "lam", r"real number"),
    ({"voxel_size": 0}, "voxel_size", r"finite number > 0"),
    ({"voxel_size": INF}, "voxel_size", r"finite number > 0"),
    ({"h": 0.0}, "h", r"finite number > 0"),
    ({"h_init": -2.0}, "h_init", r"finite number > 0"),
    ({"tol": -1e-3}, "tol", r"finite number >= 0"),
    ({"rtol": NAN}, "rtol", r"finite number >= 0"),
    ({"max_iter": -1}, "max_iter", r"integer >= 1, got -1"),
    ({"max_iter": 0}, "max_iter", r"integer >= 1"),
    ({"max_iter": 2.5}, "max_iter", r"integer >= 1"),
    ({"rim_voxels": 0}, "rim_voxels", r"finite number > 0"),
    ({"method": "bfgs"}, "method", r"unknown method 'bfgs'; choose one of \['gd', 'lbfgs'"),
    ({"dtype": torch.float16}, "dtype", r"torch.float32 or torch.float64"),
    ({"device": "banana"}, "device", r"not a device"),
    ({"device": "meta"}, "device", r"not supported; use 'cpu' or 'cuda"),
])
def test_flatten_mesh_bad_arguments(slab, kw, name, match):
    v, t, _ = slab
    _raises(name, match, tf.flatten_mesh, v, t, **kw)


@pytest.mark.skipif(torch.cuda.is_available(), reason="CUDA is available here")
def test_cuda_without_cuda_is_an_argument_error(slab):
    v, t, _ = slab
    _raises("device", r"'cuda' requested but CUDA is not available", tf.flatten_mesh, v, t,
            device="cuda")


@pytest.mark.parametrize("fill,match", [
    (0, r"no fetal \(1\) vertex"),
    (7, r"values must be 0 \(interior\), 1 \(fetal\), 2 \(maternal\) or 3 \(rim\); \d+ vertices"),
    (-1, r"e\.g\. \[-1\]"),
])
def test_uniform_labels_refused(slab, fill, match):
    v, t, _ = slab
    _raises("labels", match, tf.flatten_mesh, v, t, labels=np.full(len(v), fill))


def test_labels_shape_sides_and_boundary(slab):
    v, t, truth = slab
    lab = truth["labels"]
    _raises("labels", rf"shape \({len(v)},\), one label per input vertex, got shape \(5,\)",
            tf.flatten_mesh, v, t, labels=lab[:5])
    _raises("labels", r"integers", tf.flatten_mesh, v, t, labels=lab.astype(bool))
    _raises("labels", r"no maternal \(2\)", tf.flatten_mesh, v, t,
            labels=np.where(lab == 2, 1, lab))
    inner = np.flatnonzero(lab == 0)[:4]
    wrong = lab.copy()
    wrong[inner] = 1
    _raises("labels", r"4 interior \(non-boundary\) vertices are labelled", tf.flatten_mesh,
            v, t, labels=wrong)
    half = lab + 0.5
    _raises("labels", r"values must be", tf.flatten_mesh, v, t, labels=half)


def test_batch_overrides_are_checked_and_named(slab):
    v, t, truth = slab
    good = {"verts": v, "tets": t}
    _raises("meshes[1]['lam']", r"finite number > 0, got -3",
            tf.flatten_batch, [good, {**good, "lam": -3}])
    _raises("meshes[0]['voxel_size']", r"> 0", tf.flatten_batch, [{**good, "voxel_size": 0}])
    _raises("meshes[0]['h']", r"> 0", tf.flatten_batch, [{**good, "h": NAN}])
    _raises("meshes[1]['labels']", r"no fetal", tf.flatten_batch,
            [good, {**good, "labels": np.zeros(len(v), int)}])
    _raises("max_iter", r">= 1", tf.flatten_batch, [good], max_iter=0)
    _raises("lam", r"> 0", tf.flatten_batch, [], lam=-1)      # checked even with no meshes


def test_batch_reports_each_mesh_lam(slab):
    v, t, _ = slab
    good = {"verts": v, "tets": t}
    rs = tf.flatten_batch([good, {**good, "lam": 2.0}], voxel_size=2.0, max_iter=2, tol=0)
    assert [r.metrics["lam"] for r in rs] == [1.0, 2.0]


def test_relax_bad_arguments(slab):
    v, t, _ = slab
    _raises("max_iter", r"integer >= 1", tf.relax, v, t, v, max_iter=-1)
    _raises("tol", r">= 0", tf.relax, v, t, v, tol=-1)
    _raises("method", r"unknown method", tf.relax, v, t, v, method="sgd")
    _raises("dtype", r"float32 or torch.float64", tf.relax, v, t, v, dtype=torch.int64)
    _raises("target_energy", r"finite", tf.relax, v, t, v, target_energy=NAN)
    _raises("fixed", rf"\[0, {len(v)}\)", tf.relax, v, t, v, fixed=[0, len(v)])
    _raises("fixed", r"integer vertex indices", tf.relax, v, t, v, fixed=[0.5])


def test_flipfreegd_bad_options():
    x = torch.zeros(4, 3, requires_grad=True, dtype=torch.float64)
    tets = torch.tensor([[0, 1, 2, 3]])
    _raises("method", r"unknown method 'sgd'", tf.FlipFreeGD,
            [x], tets, "sgd")
    _raises("fraction", r"\(0, 1\]", tf.FlipFreeGD, [x], tets, "gd", fraction=1.5)
    _raises("fraction", r"\(0, 1\]", tf.FlipFreeGD, [x], tets, "gd", fraction=0)
    _raises("backtrack", r"\(0, 1\)", tf.FlipFreeGD, [x], tets, "gd", backtrack=1.0)
    _raises("armijo", r"\(0, 1\)", tf.FlipFreeGD, [x], tets, "gd", armijo=-1e-4)
    _raises("max_backtracks", r"integer >= 1", tf.FlipFreeGD, [x], tets, "gd", max_backtracks=0)
    _raises("tol", r">= 0", tf.FlipFreeGD, [x], tets, "gd", tol=-1.0)
    _raises("rtol", r">= 0", tf.FlipFreeGD, [x], tets, "gd", rtol=math.inf)


def test_helpers_accept_valid_values():
    assert fl.check_positive("lam", np.float32(2)) == 2.0
    assert fl.check_positive("voxel_size", np.array(2.5)) == 2.5        # 0-d, as np.load gives
    with pytest.raises(tf.ArgumentError, match="real number"):
        fl.check_positive("voxel_size", np.array([2.5]))
    with pytest.raises(tf.ArgumentError, match="real number"):
        fl.check_positive("voxel_size", np.array("2.5"))
    assert fl.check_positive("h", None, optional=True) is None
    assert fl.check_max_iter(np.int64(3)) == 3 and fl.check_max_iter(None) is None
    assert fl.check_device(None) == torch.device("cpu")
    assert fl.check_dtype(torch.float32) is torch.float32
    args = fl.check_solver_args(lam=1, voxel_size=2, tol=0, max_iter=1)
    assert args["lam"] == 1.0 and args["voxel_size"] == 2.0 and args["max_iter"] == 1


def test_mirrored_mesh_flattens_and_is_reported(slab):
    v, t, _ = slab
    r = tf.flatten_mesh(v * np.array([1.0, 1.0, -1.0]), t, voxel_size=2.0)
    assert r.metrics["mesh_reoriented"] is True
    assert r.metrics["flipped_tets"] == 0 and r.converged
    assert tf.flatten_mesh(v, t, voxel_size=2.0, max_iter=1, tol=0).metrics["mesh_reoriented"] is False


def test_tangled_mesh_is_refused_not_hidden(slab):
    v, t, _ = slab
    m = tf.TetMesh(v, t)
    inner = np.setdiff1d(np.arange(m.n_verts), m.boundary_vertices)[0]
    v2 = m.verts.copy()
    v2[inner] += [0.0, 0.0, 12.0]                   # pushed through its neighbours: a fold
    n_neg = int((np.linalg.det(v2[m.tets[:, 1:]] - v2[m.tets[:, :1]]) < 0).sum())
    assert n_neg > 0
    with pytest.raises(MeshError, match=rf"{n_neg} tets are inverted relative to the rest"):
        tf.flatten_mesh(v2, m.tets, voxel_size=2.0)
