"""Loading the optional compiled kernels (``torch_flatten._C``) and finding them.

Importing ``torch_flatten._C`` defines the kernel schemas ``torch.ops.torch_flatten_C.*``
(``csrc/ext.cpp``) and registers every kernel under its dispatch key: the CPU kernels
under ``CPU`` and, in a CUDA build, the CUDA kernels under ``CUDA``.  :func:`kernel` asks
the dispatcher whether a kernel is registered for a device's key.  The custom ops of
:mod:`torch_flatten.ops` call the kernel when there is one and their pure-torch reference
otherwise: without the extension, with ``TORCH_FLATTEN_NO_EXT=1``, and on devices that
have no kernel (CUDA with a CPU-only build, MPS, ...).
"""
from __future__ import annotations

import functools
import logging
import os

import torch

log = logging.getLogger("torch_flatten")

# The schemas of csrc/ext.cpp.
KERNELS = ("sd_density", "sd_density_backward", "sd_energy_fused", "sd_energy_and_grad",
           "flip_free_step", "flip_free_step_min", "sd_hessian_vector", "sd_hessian_frames",
           "amg_smooth_down", "amg_smooth_up", "lu_solve", "newton_pcg", "newton_pcg_amg",
           "ldl_factor", "nd_order", "sd_hessian_blocks")

# Kernels with a CPU implementation only: the preconditioner's multigrid levels, LU
# factorisation and substitution, which run on the CPU whatever the solver's device
# (csrc/amg_vcycle, csrc/ldl_factor, csrc/lu_solve), the Newton CG on the CPU with
# that LU or that multigrid (csrc/newton_pcg), and the per-tet Hessian blocks of the
# direct Newton steps, which are CPU-only (csrc/sd_hessian_blocks); and the least
# flip-free step, whose skipped roots pay in a sequential loop (on other devices the
# per-tet kernel and its minimum run).
CPU_ONLY_KERNELS = ("flip_free_step_min", "amg_smooth_down", "amg_smooth_up", "lu_solve",
                    "newton_pcg", "newton_pcg_amg", "ldl_factor", "nd_order",
                    "sd_hessian_blocks")

_loaded = None


def extension_loaded() -> bool:
    """True when the compiled kernels are registered (and not disabled)."""
    global _loaded
    if _loaded is None:
        _loaded = False
        if os.environ.get("TORCH_FLATTEN_NO_EXT", "") not in ("", "0"):
            log.info("torch_flatten: compiled kernels disabled by TORCH_FLATTEN_NO_EXT; "
                     "using the pure-torch path")
        else:
            try:
                from . import _C  # noqa: F401  (registers the kernels)
                _loaded = True
            except ImportError as exc:
                log.info("torch_flatten: compiled kernels not built (%s); using the "
                         "pure-torch path", exc)
    return _loaded


def kernel(name: str, device: torch.device):
    """The compiled kernel ``torch.ops.torch_flatten_C.<name>.default`` when the dispatcher
    has one registered under the dispatch key of ``device`` (``CPU``, ``CUDA``), else None.

    ``name`` is one of :data:`KERNELS`.  Cached per device type: the registrations do not
    change once the extension is loaded.
    """
    return _kernel_for(name, device.type)


@functools.lru_cache(maxsize=None)
def _kernel_for(name: str, device_type: str):
    if not extension_loaded() or not hasattr(torch.ops.torch_flatten_C, name):
        return None                   # not built, disabled, or a build without this op
    key = torch._C._dispatch_key_for_device(device_type)
    if not torch._C._dispatch_has_kernel_for_dispatch_key(f"torch_flatten_C::{name}", key):
        return None
    return getattr(torch.ops.torch_flatten_C, name).default


def has_kernel(device: torch.device) -> bool:
    """Whether any compiled kernel is registered for tensors on ``device``."""
    return _has_kernel_for(device.type)


@functools.lru_cache(maxsize=None)
def _has_kernel_for(device_type: str) -> bool:
    return any(_kernel_for(name, device_type) is not None for name in KERNELS)


def backend(device="cpu") -> str:
    """Which kernels run for ``device``: ``"cuda"``, ``"cpp"`` or ``"torch"``."""
    device = torch.device(device)
    if not has_kernel(device):
        return "torch"
    return "cuda" if device.type == "cuda" else "cpp"
