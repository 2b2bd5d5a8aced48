"""The custom ops of torch_flatten (``torch.ops.torch_flatten.*``).

Each op is a ``torch.library.custom_op`` with a fake (meta) implementation and, where it
is differentiable, an analytic backward registered with ``register_autograd``.  The
implementation runs the fused kernel of the compiled extension when one exists for the
tensors' device (``torch.ops.torch_flatten_C.*``, see ``csrc/``) and the pure-torch
reference otherwise, so autograd, ``opcheck`` and ``torch.compile`` see one op whichever
backend runs.

Shapes: ``verts``/``direction`` (N, 3) float, ``tets`` (K, 4) int64, ``rest_inv`` (K, 3, 3)
of the same dtype as ``verts``.
"""
from __future__ import annotations

import torch
from torch import Tensor

from . import _ext
from .step_bound import flip_free_step_reference
from .symmetric_dirichlet import (sd_density_backward_reference, sd_density_reference,
                                  sd_hessian_vector_reference)
from .template import template_density_backward_reference, template_density_reference

__all__ = ["sd_density", "sd_density_backward", "template_density", "flip_free_step",
           "sd_energy", "sd_hessian_vector", "sd_energy_fused", "sd_energy_and_grad"]


def _kernel(name: str, device: torch.device):
    """The compiled kernel ``name`` for ``device``, or None."""
    if _ext.has_kernel(device) and hasattr(torch.ops.torch_flatten_C, name):
        return getattr(torch.ops.torch_flatten_C, name)
    return None


def _check_mesh_args(verts, tets, rest_inv=None):
    torch._check(verts.dim() == 2 and verts.shape[1] == 3, lambda: "verts must be (N, 3)")
    torch._check(tets.dim() == 2 and tets.shape[1] == 4, lambda: "tets must be (K, 4)")
    torch._check(tets.dtype == torch.int64, lambda: "tets must be int64")
    if rest_inv is not None:
        torch._check(rest_inv.shape == (tets.shape[0], 3, 3), lambda: "rest_inv must be (K, 3, 3)")
        torch._check(rest_inv.dtype == verts.dtype, lambda: "rest_inv dtype must match verts")


# ---- symmetric Dirichlet density ---------------------------------------------------------
@torch.library.custom_op("torch_flatten::sd_density", mutates_args=())
def sd_density(verts: Tensor, tets: Tensor, rest_inv: Tensor) -> Tensor:
    """(K,) symmetric Dirichlet density ``||J||^2 + ||J^-1||^2`` (inf if det J <= 0)."""
    _check_mesh_args(verts, tets, rest_inv)
    k = _kernel("sd_density", verts.device)
    if k is not None:
        return k(verts.contiguous(), tets.contiguous(), rest_inv.contiguous())
    return sd_density_reference(verts, tets, rest_inv)


@sd_density.register_fake
def _(verts, tets, rest_inv):
    return verts.new_empty(tets.shape[0])


@torch.library.custom_op("torch_flatten::sd_density_backward", mutates_args=())
def sd_density_backward(grad_density: Tensor, verts: Tensor, tets: Tensor,
                        rest_inv: Tensor) -> Tensor:
    """(N, 3) gradient of ``sum_k grad_density[k] * D_k`` w.r.t. ``verts`` (analytic)."""
    _check_mesh_args(verts, tets, rest_inv)
    k = _kernel("sd_density_backward", verts.device)
    if k is not None:
        return k(grad_density.contiguous(), verts.contiguous(), tets.contiguous(),
                 rest_inv.contiguous())
    return sd_density_backward_reference(grad_density, verts, tets, rest_inv)


@sd_density_backward.register_fake
def _(grad_density, verts, tets, rest_inv):
    return torch.empty_like(verts)


def _sd_setup(ctx, inputs, output):
    verts, tets, rest_inv = inputs
    ctx.save_for_backward(verts, tets, rest_inv)


def _sd_backward(ctx, grad):
    verts, tets, rest_inv = ctx.saved_tensors
    g = sd_density_backward(grad, verts, tets, rest_inv) if ctx.needs_input_grad[0] else None
    return g, None, None


sd_density.register_autograd(_sd_backward, setup_context=_sd_setup)


def sd_energy(verts: Tensor, tets: Tensor, rest_inv: Tensor, weights: Tensor) -> Tensor:
    """Volume-weighted symmetric Dirichlet energy ``sum_k weights[k] * D_k`` (scalar)."""
    return (weights * sd_density(verts, tets, rest_inv)).sum()


# ---- fused weighted energy (one pass; kernels in csrc/sd_density) ------------------------
def _sd_energy_fused_reference(verts, tets, rest_inv, weights):
    d = sd_density_reference(verts, tets, rest_inv)
    return torch.where(weights != 0, weights * d, torch.zeros_like(d)).sum()


def _check_weights(tets, weights, verts):
    torch._check(weights.shape == tets.shape[:1], lambda: "weights must be (K,)")
    torch._check(weights.dtype == verts.dtype, lambda: "weights dtype must match verts")


@torch.library.custom_op("torch_flatten::sd_energy_fused", mutates_args=())
def sd_energy_fused(verts: Tensor, tets: Tensor, rest_inv: Tensor, weights: Tensor) -> Tensor:
    """Scalar ``sum_{k: w_k != 0} w_k D_k`` in one fused pass (no (K,) intermediate).

    Tets of zero weight contribute exactly 0 (even inverted ones, unlike
    ``(weights * sd_density(...)).sum()`` which gives NaN there); ``inf`` when a tet of
    nonzero weight is inverted.  The compiled CPU kernel accumulates in float64 over fixed
    chunks, so the value is reproducible bit for bit whatever the thread count.
    Differentiable w.r.t. ``verts`` and ``weights``.
    """
    _check_mesh_args(verts, tets, rest_inv)
    _check_weights(tets, weights, verts)
    k = _kernel("sd_energy", verts.device)
    if k is not None:
        return k(verts.contiguous(), tets.contiguous(), rest_inv.contiguous(),
                 weights.contiguous())
    return _sd_energy_fused_reference(verts, tets, rest_inv, weights)


@sd_energy_fused.register_fake
def _(verts, tets, rest_inv, weights):
    return verts.new_empty(())


def _sde_setup(ctx, inputs, output):
    ctx.save_for_backward(*inputs)


def _sde_backward(ctx, grad):
    verts, tets, rest_inv, weights = ctx.saved_tensors
    gv = gw = None
    if ctx.needs_input_grad[0]:
        gv = sd_density_backward(grad * weights, verts, tets, rest_inv)
    if ctx.needs_input_grad[3]:
        d = sd_density(verts, tets, rest_inv)
        gw = torch.where(weights != 0, grad * d, torch.zeros_like(d))
    return gv, None, None, gw


sd_energy_fused.register_autograd(_sde_backward, setup_context=_sde_setup)


@torch.library.custom_op("torch_flatten::sd_energy_and_grad", mutates_args=())
def sd_energy_and_grad(verts: Tensor, tets: Tensor, rest_inv: Tensor,
                       weights: Tensor) -> tuple[Tensor, Tensor]:
    """``(sd_energy_fused(...), d/dverts)`` in one fused pass: scalar and (N, 3).

    Not differentiable itself (it *is* the gradient); for solvers that need both.
    """
    _check_mesh_args(verts, tets, rest_inv)
    _check_weights(tets, weights, verts)
    k = _kernel("sd_energy_and_grad", verts.device)
    if k is not None:
        e, g = k(verts.contiguous(), tets.contiguous(), rest_inv.contiguous(),
                 weights.contiguous())
        return e, g
    return (_sd_energy_fused_reference(verts, tets, rest_inv, weights),
            sd_density_backward_reference(weights, verts, tets, rest_inv))


@sd_energy_and_grad.register_fake
def _(verts, tets, rest_inv, weights):
    return verts.new_empty(()), torch.empty_like(verts)


# ---- template term -----------------------------------------------------------------------
@torch.library.custom_op("torch_flatten::template_density", mutates_args=())
def template_density(verts: Tensor, target: Tensor, weight: Tensor) -> Tensor:
    """(N,) per-vertex template term ``weight * (z - target)^2``."""
    torch._check(verts.dim() == 2 and verts.shape[1] == 3, lambda: "verts must be (N, 3)")
    torch._check(target.shape == verts.shape[:1] and weight.shape == verts.shape[:1],
                 lambda: "target and weight must be (N,)")
    return template_density_reference(verts, target, weight)


@template_density.register_fake
def _(verts, target, weight):
    return verts.new_empty(verts.shape[0])


def _tpl_setup(ctx, inputs, output):
    ctx.save_for_backward(*inputs)


def _tpl_backward(ctx, grad):
    verts, target, weight = ctx.saved_tensors
    gv = template_density_backward_reference(grad, verts, target, weight)
    gt = -gv[:, 2] if ctx.needs_input_grad[1] else None
    return (gv if ctx.needs_input_grad[0] else None), gt, None


template_density.register_autograd(_tpl_backward, setup_context=_tpl_setup)


# ---- flip-free step bound ----------------------------------------------------------------
@torch.library.custom_op("torch_flatten::flip_free_step", mutates_args=())
def flip_free_step(verts: Tensor, direction: Tensor, tets: Tensor) -> Tensor:
    """(K,) float64 largest step ``t`` keeping ``det(X_k B + s P_k B) > 0`` on ``[0, t)``.

    ``inf`` where the cubic has no positive root, ``0`` for tets already inverted.
    Computed in float64 whatever the input precision.
    """
    _check_mesh_args(verts, tets)
    torch._check(direction.shape == verts.shape, lambda: "direction must match verts")
    k = _kernel("flip_free_step", verts.device)
    if k is not None:
        return k(verts.contiguous(), direction.contiguous(), tets.contiguous())
    return flip_free_step_reference(verts, direction, tets)


@flip_free_step.register_fake
def _(verts, direction, tets):
    return verts.new_empty(tets.shape[0], dtype=torch.float64)


# ---- projected Newton: Hessian-vector product -------------------------------------------
@torch.library.custom_op("torch_flatten::sd_hessian_vector", mutates_args=())
def sd_hessian_vector(v: Tensor, tets: Tensor, u: Tensor, rv: Tensor, lam_sym: Tensor,
                      lam_anti: Tensor) -> Tensor:
    """(N, 3) projected SD Hessian times ``v``; the per-tet frames come from
    :func:`torch_flatten.symmetric_dirichlet.sd_projected_hessian_frames`."""
    _check_mesh_args(v, tets)
    k = _kernel("sd_hessian_vector", v.device)
    if k is not None:
        return k(v.contiguous(), tets.contiguous(), u.contiguous(), rv.contiguous(),
                 lam_sym.contiguous(), lam_anti.contiguous())
    return sd_hessian_vector_reference(v, tets, u, rv, lam_sym, lam_anti)


@sd_hessian_vector.register_fake
def _(v, tets, u, rv, lam_sym, lam_anti):
    return torch.empty_like(v)
