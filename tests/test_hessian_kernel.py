"""Fused projected-Hessian-vector kernel (``torch.ops.torch_flatten_C.sd_hessian_vector``)
against ``sd_hessian_vector_reference``, on the frames of a deformed phantom mesh.

Parity (float64 1e-12, float32 1e-5 relative to the largest |value|), empty and
non-contiguous inputs, argument checks, bitwise CPU determinism (run to run and across
thread counts), ``opcheck`` of the Python op with the extension active, and the Newton
solver's iterates with and without the compiled kernels.  CUDA variants are skipped
without a GPU and a CUDA build.
"""
from __future__ import annotations

import numpy as np
import pytest
import torch

import torch_flatten
from torch_flatten import _ext, ops
from torch_flatten.phantoms import curved_slab_mesh
from torch_flatten.symmetric_dirichlet import (edge_matrices, sd_hessian_vector_reference,
                                               sd_projected_hessian_frames)

from kernel_params import C, DEVICES, DTYPES, RTOL, requires_extension

pytestmark = requires_extension


def stretch_twist(x):
    """A smooth deformation: anisotropic stretch, twist about z, a bend."""
    x = x.clone()
    x[:, 0] *= 1.25
    x[:, 1] *= 0.9
    th = 0.015 * x[:, 2] + 0.002 * x[:, 0]
    c, s = torch.cos(th), torch.sin(th)
    x0, x1 = c * x[:, 0] - s * x[:, 1], s * x[:, 0] + c * x[:, 1]
    return torch.stack([x0, x1, x[:, 2] + 0.004 * x0 ** 2], 1)


@pytest.fixture(scope="module")
def problem():
    """(v, tets, frames) in float64 on CPU; frames of a deformed curved slab."""
    verts, tets, _ = curved_slab_mesh()
    rest = torch.as_tensor(np.asarray(verts), dtype=torch.float64)
    tets = torch.as_tensor(np.asarray(tets), dtype=torch.int64)
    rest_inv = torch.linalg.inv(edge_matrices(rest, tets))
    x = stretch_twist(rest)
    assert bool((torch.linalg.det(edge_matrices(x, tets)) > 0).all())
    g = torch.Generator().manual_seed(0)
    w = 0.5 + torch.rand(tets.shape[0], generator=g, dtype=torch.float64)
    frames = sd_projected_hessian_frames(x, tets, rest_inv, w)
    # the twist clamp must be exercised: some lam_anti entries zero, some positive
    la = frames[3]
    assert bool((la == 0).any()) and bool((la > 0).any())
    v = torch.randn(x.shape, generator=g, dtype=torch.float64)
    return v, tets, frames


def _to(problem, dtype, device):
    v, tets, frames = problem
    return (v.to(device, dtype), tets.to(device),
            tuple(f.to(device, dtype) for f in frames))


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("dtype", DTYPES)
def test_parity_with_reference(problem, dtype, device):
    v, tets, fr = _to(problem, dtype, device)
    got = C.sd_hessian_vector(v, tets, *fr)
    want = sd_hessian_vector_reference(v, tets, *fr)
    assert got.dtype == dtype and got.shape == v.shape and got.device == v.device
    scale = want.abs().max()
    assert scale > 0
    assert float((got - want).abs().max() / scale) <= RTOL[dtype]


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("dtype", DTYPES)
def test_python_op_uses_kernel_and_handles_noncontiguous(problem, dtype, device):
    v, tets, fr = _to(problem, dtype, device)
    assert ops._kernel("sd_hessian_vector", v.device) is not None
    want = sd_hessian_vector_reference(v, tets, *fr)
    # non-contiguous views of the same values
    v_nc = torch.cat([v, v], 1)[:, ::2]
    v_nc.copy_(v)
    fr_nc = tuple(f.transpose(1, 2).contiguous().transpose(1, 2) for f in fr)
    t_nc = torch.cat([tets, tets], 1)[:, :4]
    assert not v_nc.is_contiguous() and not fr_nc[0].is_contiguous()
    assert not t_nc.is_contiguous()
    got = ops.sd_hessian_vector(v_nc, t_nc, *fr_nc)
    assert float((got - want).abs().max() / want.abs().max()) <= RTOL[dtype]


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("dtype", DTYPES)
def test_empty_inputs(dtype, device):
    e33 = torch.empty(0, 3, 3, dtype=dtype, device=device)
    t0 = torch.empty(0, 4, dtype=torch.int64, device=device)
    # no tets: zeros on every vertex
    v = torch.randn(5, 3, dtype=dtype, device=device)
    out = C.sd_hessian_vector(v, t0, e33, e33, e33, e33)
    assert out.shape == (5, 3) and out.dtype == dtype and bool((out == 0).all())
    # no vertices, no tets
    v0 = torch.empty(0, 3, dtype=dtype, device=device)
    out = C.sd_hessian_vector(v0, t0, e33, e33, e33, e33)
    assert out.shape == (0, 3) and out.dtype == dtype
    out = ops.sd_hessian_vector(v0, t0, e33, e33, e33, e33)
    assert out.shape == (0, 3)


def test_argument_checks(problem):
    v, tets, fr = problem
    with pytest.raises(RuntimeError, match="outside"):
        bad = tets.clone()
        bad[3, 2] = v.shape[0]
        C.sd_hessian_vector(v, bad, *fr)
    with pytest.raises(RuntimeError, match="dtype"):
        C.sd_hessian_vector(v, tets, fr[0].float(), *fr[1:])
    with pytest.raises(RuntimeError, match=r"\(K, 3, 3\)"):
        C.sd_hessian_vector(v, tets, fr[0][:-1], *fr[1:])
    with pytest.raises(RuntimeError, match="int64"):
        C.sd_hessian_vector(v, tets.int(), *fr)


@pytest.mark.parametrize("dtype", DTYPES)
def test_cpu_bitwise_deterministic(problem, dtype):
    v, tets, fr = _to(problem, dtype, "cpu")
    first = C.sd_hessian_vector(v, tets, *fr)
    for _ in range(3):
        assert torch.equal(C.sd_hessian_vector(v, tets, *fr), first)
    n = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        one = C.sd_hessian_vector(v, tets, *fr)
    finally:
        torch.set_num_threads(n)
    assert torch.equal(one, first)
    # equal to a serial index_add_ of the per-(tet, corner) values in tet order
    zero = torch.zeros_like(v)
    ref = sd_hessian_vector_reference(v, tets, *fr)
    assert float((first - ref).abs().max() / ref.abs().max()) <= RTOL[dtype]
    assert torch.equal(C.sd_hessian_vector(zero, tets, *fr), torch.zeros_like(v))


@pytest.mark.parametrize("device", DEVICES)
def test_opcheck_with_extension(problem, device):
    assert _ext.backend(device) in ("cpp", "cuda")
    v, tets, fr = _to(problem, torch.float64, device)
    k = 64
    sub = tets[:k]
    torch.library.opcheck(torch.ops.torch_flatten.sd_hessian_vector.default,
                          (v, sub, *(f[:k] for f in fr)))


def _flatten(**kw):
    verts, tets, _ = curved_slab_mesh()
    return torch_flatten.flatten_mesh(verts, tets, voxel_size=2.0, method="newton", **kw)


def _counting(fn, calls):
    def wrapped(name, device):
        calls.append(name)
        return fn(name, device)
    return wrapped


@pytest.mark.slow          # five whole Newton solves
def test_newton_same_iterates_with_and_without_kernel(monkeypatch):
    """The Newton solve (fixed h) with the compiled kernels against the same solve with
    only the HVP kernel off (same iterates to 1e-9: on this mesh they are bitwise equal)
    and with every kernel off (``_ext.has_kernel`` -> False): the same minimum."""
    h = 9.2    # fixed: the fitted h amplifies the energy kernels' rounding (see below)
    calls = []
    monkeypatch.setattr(ops, "_kernel", _counting(ops._kernel, calls))
    with_k = _flatten(h=h)
    assert "sd_hessian_vector" in calls              # the kernel is on the solver's path
    assert with_k.iterations > 0

    real = ops._kernel
    with monkeypatch.context() as m:
        m.setattr(ops, "_kernel", lambda name, device: None if name == "sd_hessian_vector"
                  else real(name, device))
        no_hvp = _flatten(h=h)
    assert no_hvp.iterations == with_k.iterations
    np.testing.assert_allclose(with_k.verts, no_hvp.verts, rtol=0, atol=1e-9)

    tight = dict(h=h, tol=1e-8, max_iter=100)
    with monkeypatch.context() as m:
        m.setattr(_ext, "has_kernel", lambda device: False)
        without = _flatten(h=h)
        without_tight = _flatten(**tight)
    with_tight = _flatten(**tight)
    # Every kernel off also swaps the fused energy and gradient, the frames, the bound and
    # the LU solve (1e-15-level rounding). Within a Newton step of 20-odd CG iterations
    # that grows to ~1e-3 of the step, so at the default tol the two solves stop at
    # different points inside the tolerance (0.03 mm apart on this mesh, energies 5e-8
    # relative apart). Driven to tol 1e-8, both reach the same minimum (2e-6 mm).
    assert with_k.converged and without.converged
    assert abs(without.metrics["energy"] - with_k.metrics["energy"]) \
        < 1e-6 * with_k.metrics["energy"]
    assert with_tight.converged and without_tight.converged
    assert with_tight.metrics["energy"] <= with_k.metrics["energy"]
    np.testing.assert_allclose(with_tight.verts, without_tight.verts, rtol=0, atol=1e-5)
