"""The custom ops of torch_flatten (``torch.ops.torch_flatten.*``).

Each op is a ``torch.library.custom_op``, the one op of its name whichever backend runs,
with a fake (meta) implementation and, where it is differentiable, an analytic backward
registered with ``register_autograd``, both once, here.  The implementation runs the
compiled kernel of the same name (``torch.ops.torch_flatten_C.<op>``, see ``csrc/``) when
the dispatcher has one registered for the tensors' device (:func:`_kernel`), and the
pure-torch reference otherwise, so autograd, ``opcheck`` and ``torch.compile`` see the
same op on every backend.

Shapes: ``verts``/``direction`` (N, 3) float, ``tets`` (K, 4) int64, ``rest_inv`` (K, 3, 3)
of the same dtype as ``verts``.
"""
from __future__ import annotations

import math
import sys
import weakref

import torch
from torch import Tensor

from . import _ext
from .step_bound import flip_free_step_reference
from .symmetric_dirichlet import (sd_density_backward_reference, sd_density_reference,
                                  sd_energy_fused_reference, sd_hessian_vector_reference,
                                  sd_projected_hessian_frames)
from .template import template_density_backward_reference, template_density_reference

__all__ = ["sd_density", "sd_density_backward", "template_density", "flip_free_step",
           "flip_free_step_min", "sd_energy", "sd_hessian_vector", "sd_hessian_frames",
           "sd_energy_fused", "sd_energy_and_grad"]


def _check(cond, message):
    """``torch._check`` (a ``RuntimeError`` with ``message()``), without its first-call
    import of the symbolic-shapes machinery (sympy, about a second) when ``cond`` is a
    plain bool, as it is outside tracing."""
    if isinstance(cond, bool):
        if not cond:
            raise RuntimeError(message())
        return
    torch._check(cond, message)


def _kernel(name: str, device: torch.device):
    """The compiled kernel ``torch_flatten_C::<name>`` registered for ``device``'s dispatch
    key, or None (then the reference runs)."""
    return _ext.kernel(name, device) if _ext.has_kernel(device) else None


def _is_real(t: Tensor) -> bool:
    """False for fake / meta tensors (tracing, ``opcheck``), whose values cannot be read."""
    from torch._subclasses.fake_tensor import is_fake
    return t.device.type != "meta" and not is_fake(t)


def _check_mesh_args(op, verts, tets, rest_inv=None, *, vname="verts", any_float=False):
    """The shape, dtype, device and index checks of every op, before the kernel dispatch.

    Both backends run them, so the pure-torch reference and the compiled kernel refuse
    the same inputs with the same ``RuntimeError`` messages (``"<op>: <problem>"``, as the
    kernels' own checks word them).  The index-range check reads the data, so it is
    skipped for fake / meta tensors.
    """
    _check(verts.dim() == 2 and verts.shape[1] == 3,
                 lambda: f"{op}: {vname} must be (N, 3), got {list(verts.shape)}")
    if any_float:                 # flip_free_step computes in float64 whatever it gets
        _check(verts.dtype.is_floating_point,
                     lambda: f"{op}: verts and direction must be floating point")
    else:
        _check(verts.dtype in (torch.float32, torch.float64),
                     lambda: f"{op}: {vname} must be float32 or float64, got {verts.dtype}")
    _check(tets.dim() == 2 and tets.shape[1] == 4,
                 lambda: f"{op}: tets must be (K, 4), got {list(tets.shape)}")
    _check(tets.dtype == torch.int64, lambda: f"{op}: tets must be int64, got {tets.dtype}")
    _check(tets.device == verts.device, lambda: f"{op}: all tensors must be on one device")
    if rest_inv is not None:
        _check_frame(op, "rest_inv", rest_inv, tets, verts, vname)
    _check_indices(op, tets, verts.shape[0])


def _check_frame(op, name, f, tets, verts, vname="verts"):
    _check(f.dim() == 3 and f.shape[0] == tets.shape[0] and f.shape[1:] == (3, 3),
                 lambda: f"{op}: {name} must be (K, 3, 3), got {list(f.shape)}")
    _check(f.dtype == verts.dtype, lambda: f"{op}: {name} dtype must match {vname}")
    _check(f.device == verts.device, lambda: f"{op}: all tensors must be on one device")


def _check_per_tet(op, name, t, tets, verts):
    _check(t.dim() == 1 and t.shape[0] == tets.shape[0],
                 lambda: f"{op}: {name} must be (K,), got {list(t.shape)}")
    _check(t.dtype == verts.dtype, lambda: f"{op}: {name} dtype must match verts")
    _check(t.device == verts.device, lambda: f"{op}: all tensors must be on one device")


# The tets tensor that last passed _check_indices on the CPU with the compiled kernels
# loaded: (weak reference, its version counter, n_verts).
_indices_ok = None


def _check_indices(op, tets, n_verts):
    """Every vertex index of ``tets`` in ``[0, n_verts)``: negative indices would wrap in
    torch indexing (and read the wrong vertex) where the kernels refuse them.

    A solver passes one ``tets`` tensor to every call (a Newton CG, one Hessian product
    per iteration; 1.6 ms of 20 at 289k tets): on the CPU with the compiled kernels,
    which check every index themselves, the same unmodified tensor object (a weak
    reference, and its version counter) with the same ``n_verts`` is not read again.
    """
    global _indices_ok
    if tets.numel() == 0 or not _is_real(tets):
        return
    cached = tets.device.type == "cpu" and _ext.has_kernel(tets.device)
    last = _indices_ok
    if (cached and last is not None and last[0]() is tets and last[1] == tets._version
            and last[2] == n_verts):
        return
    lo, hi = torch.aminmax(tets)
    if int(lo) >= 0 and int(hi) < n_verts:
        if cached:
            _indices_ok = (weakref.ref(tets), tets._version, n_verts)
        return
    bad = ((tets < 0) | (tets >= n_verts)).any(dim=1)
    k = int(torch.nonzero(bad)[0, 0])
    raise RuntimeError(f"{op}: tets[{k}] has a vertex index outside [0, {n_verts})")


# ---- symmetric Dirichlet density ---------------------------------------------------------
@torch.library.custom_op("torch_flatten::sd_density", mutates_args=())
def sd_density(verts: Tensor, tets: Tensor, rest_inv: Tensor) -> Tensor:
    """(K,) symmetric Dirichlet density ``||J||^2 + ||J^-1||^2`` (inf if det J <= 0)."""
    _check_mesh_args("sd_density", verts, tets, rest_inv)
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
    _check_mesh_args("sd_density_backward", verts, tets, rest_inv)
    _check_per_tet("sd_density_backward", "grad_density", grad_density, tets, verts)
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
@torch.library.custom_op("torch_flatten::sd_energy_fused", mutates_args=())
def sd_energy_fused(verts: Tensor, tets: Tensor, rest_inv: Tensor, weights: Tensor) -> Tensor:
    """Scalar ``sum_{k: w_k != 0} w_k D_k`` in one fused pass (no (K,) intermediate).

    Tets of zero weight contribute exactly 0 (even inverted ones, unlike
    ``(weights * sd_density(...)).sum()`` which gives NaN there); ``inf`` when a tet of
    nonzero weight is inverted.  The compiled CPU kernel accumulates in float64 over fixed
    chunks, so the value is reproducible bit for bit whatever the thread count.
    Differentiable w.r.t. ``verts`` and ``weights``.
    """
    _check_mesh_args("sd_energy_fused", verts, tets, rest_inv)
    _check_per_tet("sd_energy_fused", "weights", weights, tets, verts)
    k = _kernel("sd_energy_fused", verts.device)
    if k is not None:
        return k(verts.contiguous(), tets.contiguous(), rest_inv.contiguous(),
                 weights.contiguous())
    return sd_energy_fused_reference(verts, tets, rest_inv, weights)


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
    _check_mesh_args("sd_energy_and_grad", verts, tets, rest_inv)
    _check_per_tet("sd_energy_and_grad", "weights", weights, tets, verts)
    k = _kernel("sd_energy_and_grad", verts.device)
    if k is not None:
        e, g = k(verts.contiguous(), tets.contiguous(), rest_inv.contiguous(),
                 weights.contiguous())
        return e, g
    return (sd_energy_fused_reference(verts, tets, rest_inv, weights),
            sd_density_backward_reference(weights, verts, tets, rest_inv))


@sd_energy_and_grad.register_fake
def _(verts, tets, rest_inv, weights):
    return verts.new_empty(()), torch.empty_like(verts)


# ---- template term -----------------------------------------------------------------------
@torch.library.custom_op("torch_flatten::template_density", mutates_args=())
def template_density(verts: Tensor, target: Tensor, weight: Tensor) -> Tensor:
    """(N,) per-vertex template term ``weight * (z - target)^2``."""
    _check(verts.dim() == 2 and verts.shape[1] == 3, lambda: "verts must be (N, 3)")
    _check(target.shape == verts.shape[:1] and weight.shape == verts.shape[:1],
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
def _check_step_args(op, verts, direction, tets):
    """The checks of the flip-free step ops: the mesh's, and ``direction`` like ``verts``."""
    _check_mesh_args(op, verts, tets, any_float=True)
    _check(direction.shape == verts.shape, lambda: f"{op}: direction must have verts' shape")
    _check(direction.dtype.is_floating_point,
           lambda: f"{op}: verts and direction must be floating point")
    _check(direction.device == verts.device,
           lambda: f"{op}: all tensors must be on one device")


@torch.library.custom_op("torch_flatten::flip_free_step", mutates_args=())
def flip_free_step(verts: Tensor, direction: Tensor, tets: Tensor) -> Tensor:
    """(K,) float64 largest step ``t`` keeping ``det(X_k B + s P_k B) > 0`` on ``[0, t)``.

    ``inf`` where the cubic has no positive root, ``0`` for tets already inverted.
    Computed in float64 whatever the input precision.
    """
    _check_step_args("flip_free_step", verts, direction, tets)
    return _flip_free_steps(verts, direction, tets)


def _flip_free_steps(verts, direction, tets):
    """:func:`flip_free_step` of checked arguments: the kernel, else the reference."""
    k = _kernel("flip_free_step", verts.device)
    if k is not None:
        return k(verts.contiguous(), direction.contiguous(), tets.contiguous())
    return flip_free_step_reference(verts, direction, tets)


@flip_free_step.register_fake
def _(verts, direction, tets):
    return verts.new_empty(tets.shape[0], dtype=torch.float64)


@torch.library.custom_op("torch_flatten::flip_free_step_min", mutates_args=())
def flip_free_step_min(verts: Tensor, direction: Tensor, tets: Tensor) -> Tensor:
    """() float64 least :func:`flip_free_step` over the tets, ``inf`` for none.

    Equal to ``flip_free_step(verts, direction, tets).amin()``.  The CPU kernel finds
    the cubic's root only where the tet's step may be below the least found so far
    (3.6-5.9x faster on the Newton directions measured); other devices take the per-tet
    op and its minimum.
    """
    _check_step_args("flip_free_step_min", verts, direction, tets)
    k = _kernel("flip_free_step_min", verts.device)
    if k is not None:
        return k(verts.contiguous(), direction.contiguous(), tets.contiguous())
    per_tet = _flip_free_steps(verts, direction, tets)     # checked above
    if per_tet.numel() == 0:
        return per_tet.new_full((), math.inf)
    return per_tet.amin()


@flip_free_step_min.register_fake
def _(verts, direction, tets):
    return verts.new_empty((), dtype=torch.float64)


# ---- projected Newton: Hessian-vector product -------------------------------------------
@torch.library.custom_op("torch_flatten::sd_hessian_vector", mutates_args=())
def sd_hessian_vector(v: Tensor, tets: Tensor, u: Tensor, rv: Tensor, lam_sym: Tensor,
                      lam_anti: Tensor) -> Tensor:
    """(N, 3) projected SD Hessian times ``v``; the per-tet frames come from
    :func:`sd_hessian_frames`."""
    _check_mesh_args("sd_hessian_vector", v, tets, vname="v")
    for name, f in (("u", u), ("rv", rv), ("lam_sym", lam_sym), ("lam_anti", lam_anti)):
        _check_frame("sd_hessian_vector", name, f, tets, v, "v")
    k = _kernel("sd_hessian_vector", v.device)
    if k is not None:
        return k(v.contiguous(), tets.contiguous(), u.contiguous(), rv.contiguous(),
                 lam_sym.contiguous(), lam_anti.contiguous())
    return sd_hessian_vector_reference(v, tets, u, rv, lam_sym, lam_anti)


@sd_hessian_vector.register_fake
def _(v, tets, u, rv, lam_sym, lam_anti):
    return torch.empty_like(v)


# ---- projected Newton: the per-tet eigensystem ------------------------------------------
@torch.library.custom_op("torch_flatten::sd_hessian_frames", mutates_args=())
def sd_hessian_frames(verts: Tensor, tets: Tensor, rest_inv: Tensor, weights: Tensor,
                      clamp: bool = True) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Per-tet eigensystem of the weighted symmetric Dirichlet Hessian, the frames that
    :func:`sd_hessian_vector` applies.

    One fused pass per tet (``csrc/sd_hessian_frames``); the reference is
    :func:`torch_flatten.symmetric_dirichlet.sd_projected_hessian_frames`, whose conventions
    it follows (rotation-variant SVD ``F = U diag(s) V^T`` with ``det U = det V = +1``,
    ``|s|`` decreasing).  Not differentiable (the frames of a Hessian).

    Parameters
    ----------
    verts : (N, 3) float32 or float64, current positions.
    tets : (K, 4) int64.
    rest_inv : (K, 3, 3), ``(Z_k B)^{-1}``, dtype of ``verts``.
    weights : (K,), per-tet weights, dtype of ``verts``.
    clamp : clamp the twist eigenvalues at 0 (the PSD projection); ``False`` keeps the
        exact Hessian.

    Returns
    -------
    u, rv, lam_sym, lam_anti : each (K, 3, 3) of the dtype of ``verts``: left rotations
        ``U``; ``rest_inv @ V``; the weights of ``sym(U^T dF V)`` (scaling modes on the
        diagonal, flips off it) and of its skew part (twists), times ``weights``.

    Notes
    -----
    An inverted tet (``det F < 0``) gets ``s[2] < 0`` and the eigenvalue formulas
    evaluated there: its flip eigenvalues that involve ``s[2]`` can be negative, so its
    frames are not PSD even with ``clamp``.  A collapsed tet (``det F = 0``) gets
    non-finite eigenvalues.  The solver never evaluates either (its energy is ``inf``
    there).  Within a repeated singular value the vectors may differ between the
    backends; the Hessian they define does not.
    """
    _check_mesh_args("sd_hessian_frames", verts, tets, rest_inv)
    _check_per_tet("sd_hessian_frames", "weights", weights, tets, verts)
    k = _kernel("sd_hessian_frames", verts.device)
    if k is not None:
        return k(verts.contiguous(), tets.contiguous(), rest_inv.contiguous(),
                 weights.contiguous(), clamp)
    u, rv, lam_sym, lam_anti = sd_projected_hessian_frames(verts, tets, rest_inv, weights,
                                                           clamp=clamp)
    return u, rv, lam_sym, lam_anti


@sd_hessian_frames.register_fake
def _(verts, tets, rest_inv, weights, clamp=True):
    k = tets.shape[0]
    return tuple(verts.new_empty(k, 3, 3) for _ in range(4))


# ---- the solver's inner loop -------------------------------------------------------------
def hessian_vector_unchecked(device: torch.device):
    """The backend of :func:`sd_hessian_vector` on ``device``, called without the op.

    A Newton step applies the Hessian 10-60 times to vectors it made itself, with the
    frames of one :func:`sd_hessian_frames` call that the op has checked.  The op's
    dispatch and argument checks cost about 120 us a call, a fifth of the product at
    6,000 tets and nearly all of it at a few hundred (a local solve,
    :mod:`torch_flatten.local_solve`).  Same arguments and result as the op; no checks,
    no autograd.
    """
    k = _kernel("sd_hessian_vector", device)
    return k if k is not None else sd_hessian_vector_reference


# ---- first call without torch._dynamo ----------------------------------------------------
def _defer_dynamo_import(op) -> None:
    """Let ``op``'s backends run without importing ``torch._dynamo`` until it is loaded.

    ``torch.library`` wraps every backend function in ``torch._disable_dynamo``, which
    imports ``torch._dynamo`` on the op's first call (about 3 s of CPU, the whole of a
    small solve) so that a compiled region never traces into the backend.  No compiled
    region can run before ``torch._dynamo`` is imported, so until then the backend is
    called directly; once it is loaded (``torch.compile``, ``opcheck``) the call goes
    through ``torch._dynamo.disable`` as torch intends.  The hook is the attribute that
    ``_disable_dynamo`` caches its wrapper in; without it (another torch) nothing changes.
    """
    for wrapper in getattr(op, "_backend_fns", {}).values():
        raw = getattr(wrapper, "__wrapped__", None)
        if raw is None or hasattr(raw, "__dynamo_disable"):
            continue
        disabled = []

        def call(*args, _raw=raw, _disabled=disabled, **kwargs):
            if "torch._dynamo" not in sys.modules:
                return _raw(*args, **kwargs)
            if not _disabled:
                import torch._dynamo
                _disabled.append(torch._dynamo.disable(_raw, recursive=True, wrapping=False))
            return _disabled[0](*args, **kwargs)

        raw.__dynamo_disable = call


#: Every ``torch.library.custom_op`` of this module.
_CUSTOM_OPS = (sd_density, sd_density_backward, sd_energy_fused, sd_energy_and_grad,
               template_density, flip_free_step, flip_free_step_min, sd_hessian_vector,
               sd_hessian_frames)
for _op in _CUSTOM_OPS:
    _defer_dynamo_import(_op)
